"""The `pi05` console script.

pi05 run [--preset tiny|small|base] [--out runs/NAME] [--compare NAME ...] [--set FIELD=VALUE]
pi05 latency --run DIR [--delay D --execute S]   # sync vs naive vs RTC under an injected delay
pi05 tour [--out DIR]        # a one-minute model tour on the CPU
pi05 zoo [NAME ...]          # parameter counts of the named VLAs
pi05 robots                  # the registered robots (`python -m embodiments list`)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


def mask_picture(mask, groups: list[tuple[str, int]], *, max_per_group: int = 16) -> str:
    """ASCII picture of an attention mask (rows: queries, columns: keys; '#' may attend). Groups of more
    than `max_per_group` tokens (the image patches) are drawn in 4 cells of blocks of tokens."""
    import numpy as np

    m = np.asarray(mask, bool)
    if sum(n for _, n in groups) != m.shape[0]:
        raise ValueError(
            f"mask_picture: groups cover {sum(n for _, n in groups)} tokens, mask has {m.shape[0]}"
        )
    blocks, labels, start = [], [], 0
    for name, n in groups:
        size = 1 if n <= max_per_group else -(-n // 4)
        for i in range(start, start + n, size):
            blocks.append(slice(i, min(i + size, start + n)))
            labels.append(name[0].upper())
        start += n
    rows = [
        f"{lab} " + "".join("#" if m[r, c].any() else "." for c in blocks)
        for r, lab in zip(blocks, labels, strict=False)
    ]
    legend = "  ".join(f"{g[0][0].upper()}={g[0]} ({g[1]} tokens)" for g in groups)
    return "\n".join(rows) + f"\n{legend}; groups over {max_per_group} tokens are drawn in 4 cells"


def tour(out: str | os.PathLike = "runs/tour") -> dict:
    """Build pi05-dummy, print parameters by component, draw the attention mask, sample and infer."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import pi05
    from pi05.expert import Suffix  # noqa: F401  (the suffix type the mask is built from)
    from pi05.prompt import PromptConfig, PromptLayout, batch
    from pi05.text import default
    from pi05.vla import embed_prefix, embed_suffix, joint_attention
    from recipes import zoo

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    name = "pi05-dummy"
    counts = zoo.param_counts(name)
    print(f"== {name}: parameters by component")
    for k, v in counts.items():
        print(f"  {k:<12}{v:>12,}")
    model = zoo.build(name, key=jax.random.key(0))
    cfg = model.config
    layout = PromptLayout(default(), PromptConfig.small(max_len=cfg.max_token_len))
    state = np.linspace(-0.8, 0.8, 4, dtype=np.float32)  # four dims: the prompt fits 48 tokens
    toks = layout.subtask("put the red cup in the sink", subtask="pick up the red cup", state=state)
    s = cfg.vision.image_size
    rng = np.random.default_rng(0)
    images = {c: jnp.asarray(rng.uniform(-1, 1, (1, s, s, 3)), jnp.float32) for c in cfg.cameras}
    obs = pi05.Observation.make(
        images, np.pad(state, (0, cfg.state_dim - state.size))[None], **batch([toks]).asdict()
    )
    # The mask of one training example: images, prompt (bidirectional), subtask target (causal),
    # action suffix (sees the prompt and the subtask, nothing sees it).
    prefix = embed_prefix(model, obs)
    x_t = jnp.zeros((1, cfg.action_horizon, cfg.action_dim))
    suffix = embed_suffix(model, obs, x_t, jnp.full((1,), 0.5))
    mask, _ = joint_attention(prefix, suffix)
    n_prompt = int((toks.token_mask & ~toks.token_ar_mask).sum())
    n_target = int((toks.token_mask & toks.token_ar_mask).sum())
    valid = np.concatenate([np.asarray(prefix.mask[0]), np.ones(suffix.tokens.shape[1], bool)])
    m = np.asarray(mask[0])[np.ix_(valid, valid)]
    n_img = int(np.asarray(prefix.mask[0, : len(cfg.cameras) * cfg.vision.num_patches]).sum())
    groups = [("images", n_img), ("prompt", n_prompt), ("subtask", n_target), ("actions", cfg.action_horizon)]
    print("\n== attention mask of one π0.5 example (rows attend to columns)")
    print(mask_picture(m, groups))
    _mask_png(m, groups, out / "attention_mask.png")
    print(f"  picture: {out / 'attention_mask.png'}")
    key = jax.random.key(1)
    acts = eqx_jit(pi05.sample_actions)(model, obs, key=key, num_steps=5)
    print(
        f"\n== sample_actions: chunk {tuple(acts.shape)}, "
        f"first step {np.round(np.asarray(acts[0, 0, :4]), 3)}"
    )
    q = layout.subtask("put the red cup in the sink", state=state)
    obs_q = pi05.Observation.make(
        images,
        obs.state,
        q.tokens[None],
        token_mask=q.token_mask[None],
        token_expert_mask=q.token_expert_mask[None],
    )
    res = eqx_jit(pi05.infer)(
        obs=obs_q, model=model, max_subtask_tokens=6, eos_id=layout.text.eos_id, key=key
    )
    ids = [
        int(i)
        for i in np.asarray(res.subtask[0, : int(res.subtask_lengths[0])])
        if int(i) < layout.text.vocab_size
    ]
    print(
        f"== infer (untrained, so the words are noise): subtask ids {ids} -> {layout.text.decode(ids)!r}; "
        f"actions {tuple(res.actions.shape)}"
    )
    seconds = time.perf_counter() - t0
    print(f"\ntour done in {seconds:.1f}s. Next: `pi05 run` trains and evaluates a π0.5 in simulation.")
    return {"counts": counts, "mask": m, "groups": groups, "seconds": seconds}


def eqx_jit(f):
    import equinox as eqx

    return eqx.filter_jit(f)


def _mask_png(m, groups, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.2, 4.2))
    ax.imshow(m, cmap="Greys", interpolation="nearest")
    edges, pos = [], 0
    for name, n in groups:
        ax.text(-1.5, pos + n / 2, name, ha="right", va="center", fontsize=7)
        pos += n
        edges.append(pos - 0.5)
    for e in edges[:-1]:
        ax.axhline(e, color="C3", lw=0.6)
        ax.axvline(e, color="C3", lw=0.6)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title("attention: rows (queries) attend to black columns", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(prog="pi05", description="π0.5 and friends: the main job, a tour, the zoo.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="the main job: data, FAST, pre/post-training, evaluation, report")
    r.add_argument("--preset", default="tiny", choices=["tiny", "small", "base"])
    r.add_argument("--out", default=None, help="run directory (default runs/<preset>)")
    r.add_argument("--compare", nargs="*", default=[], metavar="NAME", help="extra variants to compare")
    r.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a preset field (JSON value), e.g. --set model.patch_size=8 --set posttrain_steps=3600",
    )
    r.add_argument("--steps-scale", type=float, default=1.0, help=argparse.SUPPRESS)
    r.add_argument("--data-scale", type=float, default=1.0, help=argparse.SUPPRESS)
    r.add_argument("--no-video", action="store_true")
    rp = sub.add_parser("report", help="rewrite a run's report.md and figure from its eval JSONs")
    rp.add_argument("run", help="a `pi05 run` directory (preset.json and eval/*.json; no data needed)")
    la = sub.add_parser("latency", help="a trained run under injected inference delay: sync / naive / RTC")
    la.add_argument("--run", required=True, help="a finished `pi05 run` directory")
    la.add_argument("--tasks", nargs="*", default=None, help="default: the preset's eval tasks")
    la.add_argument("--delay", type=int, default=None, help="control steps (default: horizon // 3)")
    la.add_argument("--execute", type=int, default=None, help="steps per inference (default: the delay)")
    la.add_argument("--episodes", type=int, default=None, help="default: the preset's eval episodes")
    la.add_argument("--beta", type=float, default=5.0, help="RTC guidance clip")
    t = sub.add_parser("tour", help="a quick model tour (CPU, under a minute)")
    t.add_argument("--out", default="runs/tour")
    z = sub.add_parser("zoo", help="parameter counts of the named VLAs")
    z.add_argument("names", nargs="*")
    rb = sub.add_parser("robots", help="the registered robots (python -m embodiments list)")
    rb.add_argument("rest", nargs="*", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.cmd == "run":
        from recipes import experiment

        if a.set and a.out is None:  # stages resume from what the directory holds: keep runs apart
            ap.error("--set needs --out: a run directory of its own (stages resume from what one holds)")
        p = experiment.preset(a.preset).scaled(a.steps_scale, a.data_scale).overridden(a.set)
        res = experiment.run(p, a.out, tuple(a.compare), video=not a.no_video)
        print(Path(res["report"]).read_text())
    elif a.cmd == "report":
        from recipes import experiment

        print(Path(experiment.report(a.run)["report"]).read_text())
    elif a.cmd == "latency":
        from recipes import experiment_latency

        res = experiment_latency.run(
            a.run,
            tasks=tuple(a.tasks) if a.tasks else None,
            delay=a.delay,
            execute=a.execute,
            episodes=a.episodes,
            beta=a.beta,
        )
        print((Path(res["dir"]) / "latency.md").read_text())
    elif a.cmd == "tour":
        tour(a.out)
    elif a.cmd == "zoo":
        from recipes import zoo

        zoo.main(a.names)
    elif a.cmd == "robots":
        import importlib

        code = importlib.import_module("embodiments.__main__").main(["list", *a.rest])
        if code:
            raise SystemExit(code)


if __name__ == "__main__":
    main()
