"""Batched simulated evaluation: N episodes in parallel, the policy called once per executed chunk.

    python -m recipes.evaluate --task dishes_in_sink --policy expert --n 8 --backend host

Backends: `mjx` runs everything (reset, policy, ray-cast images, physics) in one jitted program,
`vmap` over episodes and `lax.scan` over chunks — the accelerator path; `host` runs the physics in
C MuJoCo (see embodiments/sim/host.py) with the same task logic — the fast path on a CPU.

A policy is `policy(obs, key) -> chunk [B, H, A]` with obs = {"images": {camera: [B, h, w, 3] in
[-1, 1]}, "state": [B, S], "prompt": tokens from `tokenize(prompts)` (or the list of strings),
"sim": the privileged task state (only scripted experts may read it)}. The first `execute` actions
of each chunk run open loop. The report gives per task the mean rubric score (fraction of the
maximum points) with a 95 % CI, the success rate (Wilson 95 % CI) and the language-following rate,
a bar chart and a video of a few episodes.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import pathlib
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from embodiments.sim import experts, host, household
from embodiments.sim.tasks import Task


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalConfig:
    task: str = "dishes_in_sink"
    n_episodes: int = 8
    split: str = "train"
    execute: int = 1  # actions run open loop per policy call
    backend: str = "host"
    seed: int = 0
    image_size: int = 32
    horizon: int | None = None  # control steps; None uses the task's
    video_episodes: int = 2

    def __post_init__(self):
        if self.backend not in ("host", "mjx"):
            raise ValueError(f"EvalConfig.backend: expected 'host' or 'mjx', got {self.backend!r}")
        if self.execute < 1 or self.n_episodes < 1:
            raise ValueError(
                f"EvalConfig: execute and n_episodes must be >= 1, got {self.execute}, {self.n_episodes}"
            )


def expert_policy(task: Task) -> Callable:
    """The scripted expert as a policy (reads obs["sim"]), chunk length 1."""
    fn = jax.jit(lambda state: jax.vmap(experts.expert(task))(state)[0][:, None, :])
    return blind(lambda obs, key: fn(obs["sim"]))


RANDOM_BASE = 0.5  # the random policy's base velocity bound (m/s, m/s, rad/s) on mobile robots


def random_policy(task: Task, horizon: int = 1) -> Callable:
    """Uniform joint targets within the joint range, random base velocity and gripper."""
    lo = np.concatenate([[-RANDOM_BASE] * 3 * task.robot.holonomic_base, task.arm_range[:, 0], [0.0]]).astype(
        np.float32
    )
    hi = np.concatenate([[RANDOM_BASE] * 3 * task.robot.holonomic_base, task.arm_range[:, 1], [1.0]]).astype(
        np.float32
    )

    def policy(obs, key):
        b = obs["state"].shape[0]
        return jax.random.uniform(key, (b, horizon, lo.shape[0]), minval=lo, maxval=hi)

    return blind(policy)


def _check_chunk(chunk, batch: int, execute: int, action_dim: int):
    if chunk.ndim != 3 or chunk.shape[0] != batch or chunk.shape[1] < execute or chunk.shape[2] != action_dim:
        raise ValueError(
            f"policy chunk: expected shape ({batch}, >= {execute}, {action_dim}), got {tuple(chunk.shape)}"
        )


def blind(policy: Callable) -> Callable:
    """Marks a policy that reads no camera: the evaluator then renders no images for it and its
    observations hold the robot state, the prompt and the simulator state only."""
    policy.blind = True
    return policy


def _observe_fn(task: Task, images: bool) -> Callable:
    if images:
        return task.observe_batch
    return lambda state: {"state": jax.vmap(task.proprio)(state)}


def _obs(task, state, prompts, images: bool = True):
    return {**_observe_fn(task, images)(state), "prompt": prompts, "sim": state}


@functools.lru_cache(maxsize=32)
def _host_fns(task: Task, images: bool = True) -> tuple[Callable, Callable]:
    """The host backend's jitted batch observation and rubric, compiled once per task object (the
    evaluator runs the same task for every variant and latency mode)."""
    return jax.jit(_observe_fn(task, images)), jax.jit(jax.vmap(task.rubric))


def run(
    config: EvalConfig, policy: Callable, tokenize: Callable | None = None, task: Task | None = None
) -> dict:
    """Runs the episodes; returns per-episode rubric arrays, prompts and video qpos.

    `task` reuses an already built task (it must match `config.task`, split and image size).
    """
    task = task or household.make(config.task, split=config.split, image_size=config.image_size)
    horizon = config.horizon or task.config.horizon
    n_chunks = -(-horizon // config.execute)
    keys = jax.random.split(jax.random.key(config.seed), config.n_episodes)
    k_pol = jax.random.split(jax.random.key(config.seed + 1), n_chunks)
    v = min(config.video_episodes, config.n_episodes)
    layout0, _, target0 = jax.vmap(task.initial)(keys)
    prompts = [
        task.prompt(jax.tree.map(lambda x, i=i: np.asarray(x[i]), layout0), int(target0[i]))
        for i in range(config.n_episodes)
    ]
    tokens = tokenize(prompts) if tokenize else prompts
    b, k, a = config.n_episodes, config.execute, task.action_dim
    images = not getattr(policy, "blind", False)
    if config.backend == "mjx":
        if not tokenize:
            tokens = None  # strings cannot enter the jitted loop

        def loop(keys, tokens):
            state = jax.vmap(task.reset)(keys)

            def chunk_step(state, key):
                chunk = policy(_obs(task, state, tokens, images), key)
                _check_chunk(chunk, b, k, a)

                def act(state, action):
                    state = jax.vmap(task.step)(state, action)
                    return state, state.data.qpos[:v]

                return jax.lax.scan(act, state, jnp.swapaxes(chunk[:, :k], 0, 1))

            state, qpos = jax.lax.scan(chunk_step, state, k_pol)
            return state, qpos.reshape(-1, *qpos.shape[2:])

        state, qpos = jax.jit(loop)(keys, tokens)
        rubric = jax.vmap(task.rubric)(state)
    else:
        sim = host.HostSim(task)
        state = sim.reset(keys)
        obs_fn, rubric_fn = _host_fns(task, images)
        qpos = []
        for c in range(n_chunks):
            obs = {**obs_fn(state), "prompt": tokens, "sim": state}
            chunk = np.asarray(policy(obs, k_pol[c]))  # the policy jits itself; prompts may be strings
            _check_chunk(chunk, b, k, a)
            for j in range(k):
                state = sim.step(state, chunk[:, j])
                qpos.append(state.data.qpos[:v])
        qpos = np.stack(qpos)
        rubric = rubric_fn(state)
    state = jax.tree.map(np.asarray, state)
    bad = np.nonzero(state.nan_actions > 0)[0]
    if bad.size:
        raise ValueError(
            f"policy actions: non-finite values (NaN/inf) in episodes {bad.tolist()} "
            f"({int(state.nan_actions.sum())} control steps); they were held, not simulated"
        )
    return {
        "task": task,
        "rubric": jax.tree.map(np.asarray, rubric),
        "prompts": prompts,
        "video_qpos": np.asarray(qpos),
        "layout": state.layout,
    }


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of `successes` in `n` trials, inside [0, 1] (at 0 or n successes the
    formula's end is 0 or 1 up to rounding, which would print as -0.00)."""
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"wilson: expected 0 <= successes <= n and n >= 1, got successes={successes}, n={n}")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, float(centre - half)), min(1.0, float(centre + half))


def summarise(result: dict) -> dict:
    r = result["rubric"]
    progress = r["points"] / r["max_points"]
    n = progress.shape[0]
    half = 1.96 * progress.std(ddof=1) / np.sqrt(n) if n > 1 else float("nan")
    return {
        "task": result["task"].config.name,
        "n": int(n),
        "progress": float(progress.mean()),
        "progress_ci95": float(half),
        "points": float(r["points"].mean()),
        "max_points": float(r["max_points"][0]),
        "success": float(r["success"].mean()),
        "success_ci95": wilson(int(r["success"].sum()), n),
        "follow": float(r["follow"].mean()),
    }


def bar_chart(summaries: list[dict], path: str | os.PathLike) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(summaries), 3.2))
    x = np.arange(len(summaries))
    ax.bar(x, [s["progress"] for s in summaries], yerr=[s["progress_ci95"] for s in summaries], capsize=4)
    ax.set_xticks(x, [s["task"].replace("_", "\n") for s in summaries], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("task progress (95% CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def video(result: dict, path: str | os.PathLike, camera: str | None = None, stride: int = 2) -> str:
    """Renders the first episodes side by side with MuJoCo's renderer; mp4 if ffmpeg, else gif."""
    import imageio

    from embodiments.sim import render

    task = result["task"]
    layout = result["layout"]
    qpos = result["video_qpos"][::stride]
    vr = render.VideoRenderer(task.mj_model, 180, 240)
    frames = []
    for t in range(qpos.shape[0]):
        row = [
            vr.frame(
                qpos[t, e], layout.geom_rgba[e], layout.geom_size[e], layout.body_pos[e], camera or "overview"
            )
            for e in range(qpos.shape[1])
        ]
        frames.append(np.concatenate(row, axis=1))
    vr.close()
    path = pathlib.Path(path)
    try:
        imageio.mimwrite(path.with_suffix(".mp4"), frames, fps=10)
        return str(path.with_suffix(".mp4"))
    except Exception:  # no ffmpeg plugin: fall back to a gif
        path.with_suffix(".mp4").unlink(missing_ok=True)
        imageio.mimwrite(path.with_suffix(".gif"), frames, duration=0.1)
        return str(path.with_suffix(".gif"))


def main(
    task: str = "all", policy: str = "expert", n: int = 8, backend: str = "host", out: str = "eval_out"
) -> None:
    """Evaluates `policy` ('expert' or 'random') on one task or all and writes the report to `out`."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    pathlib.Path(out).mkdir(parents=True, exist_ok=True)
    summaries = []
    for name in household.names() if task == "all" else (task,):
        cfg = EvalConfig(task=name, n_episodes=n, backend=backend)
        t = household.make(name)
        pol = expert_policy(t) if policy == "expert" else random_policy(t)
        result = run(cfg, pol)
        s = summarise(result)
        s["video"] = video(result, pathlib.Path(out) / f"{name}")
        summaries.append(s)
        print(json.dumps(s))
    bar_chart(summaries, pathlib.Path(out) / "progress.png")
    (pathlib.Path(out) / "summary.json").write_text(json.dumps(summaries, indent=1))


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
