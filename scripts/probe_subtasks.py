"""Does a main-job model's high level follow the prompt? The first decoded subtask on unseen scenes.

    python scripts/probe_subtasks.py RUN_DIR [--episodes 64] [--task language_following]

Loads the post-trained π0.5 of a `pi05 run` directory and runs one hierarchical inference on the first
observation of each of N unseen scenes (the report's split and seed). It prints the first prompts with
their decoded subtasks and the share of subtasks that name the prompt's item
(`recipes.experiment_eval.subtask_names_prompt_item`). The low level is not scored here: compare with
the report's follow rate.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--task", default="language_following")
    a = ap.parse_args()

    from recipes import evaluate, experiment_eval, experiment_latency

    p, model, layout, stats = experiment_latency.load_run(a.run)
    if a.task not in dict(p.tasks):
        raise SystemExit(f"--task: {a.task!r} is not a task of this run ({', '.join(t for t, _ in p.tasks)})")
    task = p.make_task(a.task, split=p.eval_split)
    pol = experiment_eval.VLAPolicy(
        model, layout, stats, task, mode="hierarchical", state_in_prompt=True, preset=p
    )
    cfg = evaluate.EvalConfig(
        task=a.task, n_episodes=a.episodes, split=p.eval_split, execute=p.execute, backend="host",
        seed=p.seed + 12345, image_size=p.image_size, horizon=p.execute, video_episodes=0,
    )  # fmt: skip
    evaluate.run(cfg, pol, task=task)  # horizon = one chunk: one call per episode
    for prompt, sub in list(zip(pol.prompts[0], pol.subtasks[0], strict=True))[:10]:
        print(f"{prompt!r:45s} -> {sub!r}")
    share = experiment_eval.subtask_names_prompt_item(pol)
    print(f"first subtask names the prompt's item: {share:.3f} of {a.episodes} episodes")


if __name__ == "__main__":
    main()
