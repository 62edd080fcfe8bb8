"""Latency-aware evaluation: the robot keeps executing while the next chunk is computed.

`DelayedPolicy` wraps a chunk policy for `recipes.evaluate.run` (host backend: the wrapper keeps the
previous chunk between calls) and simulates an inference delay of `delay` (d) control steps, with
inference started every `execute` (s) steps. Call k happens at control step k·s (sync: k·(s + d)) with
observation o_k and returns the actions for the next s steps (sync: s + d):

- `sync`:  the robot holds still for d steps (stalls), then runs new[0 : s]; the evaluator must run
           `s + d` actions per call (`LatencyConfig.eval_execute`).
- `naive`: the robot keeps running the previous chunk during the delay, then switches:
           prev[s : s + d] ++ new[d : s] (new is indexed from o_k's time, so new[0 : d] is too late).
- `rtc`:   the same stitching, with new sampled by real-time chunking against prev[s:] (its first d
           actions are then exactly prev[s : s + d]; see `pi05.rtc`).

The first call has no previous chunk: every mode holds for d steps, then runs new[d : s] (sync:
new[0 : s]). Holding = repeating the last executed action (the state, for the first call) with the
mobile base's velocity dims zeroed (`hold_dims`).

The inner policy is `inner(obs, key, prev=None, delay=0, overlap=0) -> [B, H, A]`: `prev` [B, H, A]
is the previous chunk already shifted into the new chunk's frame (`pi05.rtc.align_previous`), and
only `rtc` mode passes it. `ModelChunkPolicy`-style adapters for a trained sim policy call
`pi05.rtc.sample_actions` when `prev` is given and `pi05.sample_actions` otherwise.

Metrics per run (`DelayedPolicy.metrics()`): stall steps, calls, and the mean |Δa| at the switch
from the previous chunk to the new one (the chunk-boundary jump: inside a call's actions when d < s,
at the call boundary when d = s; 0 for sync by construction).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np

Mode = Literal["sync", "naive", "rtc"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class LatencyConfig:
    mode: Mode = "rtc"
    delay: int = 0  # d: control steps an inference takes
    execute: int = 1  # s: control steps between inference starts (sync: actions run per chunk)

    def __post_init__(self):
        if self.mode not in ("sync", "naive", "rtc"):
            raise ValueError(f"LatencyConfig.mode: expected 'sync', 'naive' or 'rtc', got {self.mode!r}")
        if self.delay < 0 or self.execute < 1:
            raise ValueError(
                f"LatencyConfig: expected delay >= 0 and execute >= 1, got {self.delay}, {self.execute}"
            )
        if self.mode != "sync" and self.delay > self.execute:
            raise ValueError(
                f"LatencyConfig: asynchronous execution needs delay <= execute (one inference in "
                f"flight), got delay={self.delay}, execute={self.execute}"
            )

    @property
    def eval_execute(self) -> int:
        """`EvalConfig.execute` for this mode: actions the evaluator runs per policy call."""
        return self.execute + self.delay if self.mode == "sync" else self.execute


class DelayedPolicy:
    """A chunk policy under simulated inference delay (see the module docstring)."""

    def __init__(self, inner: Callable[..., Any], config: LatencyConfig, *, hold_dims: Sequence[int] = ()):
        self.inner, self.config = inner, config
        self.hold_dims = np.asarray(hold_dims, np.int64)
        self.reset()

    def reset(self) -> None:
        self.prev: np.ndarray | None = None
        self.last: np.ndarray | None = None
        self.stalls = self.calls = 0
        self.jumps: list[float] = []

    def _hold(self, obs) -> np.ndarray:
        a = np.array(np.asarray(obs["state"]) if self.last is None else self.last, np.float32)
        a[:, self.hold_dims] = 0.0
        return a

    def __call__(self, obs, key) -> np.ndarray:
        cfg = self.config
        d, s = cfg.delay, cfg.execute
        self.calls += 1
        first = self.prev is None
        if cfg.mode == "rtc" and not first:
            import jax.numpy as jnp

            from pi05 import rtc

            prev, overlap = rtc.align_previous(jnp.asarray(self.prev), s)
            new = np.asarray(self.inner(obs, key, prev=prev, delay=d, overlap=overlap))
        else:
            new = np.asarray(self.inner(obs, key))
        h = new.shape[1]
        need = s if cfg.mode == "sync" or first else s + d
        if h < need:
            raise ValueError(
                f"DelayedPolicy: the chunk has {h} steps; mode {cfg.mode!r} with s={s}, d={d} needs {need}"
            )
        if cfg.mode == "sync" or first:
            hold = np.repeat(self._hold(obs)[:, None], d, axis=1)
            body = new[:, :s] if cfg.mode == "sync" else new[:, d:s]
            out = np.concatenate([hold, body], axis=1)
            self.stalls += d
        else:
            assert self.prev is not None
            out = np.concatenate([self.prev[:, s : s + d], new[:, d:s]], axis=1)
            if 0 < d < s:  # the switch to the new chunk happens inside this call's actions
                self.jumps.append(float(np.mean(np.abs(out[:, d] - out[:, d - 1]))))
            elif d == s and self.calls > 2 and self.last is not None:
                # d = s: this call runs only the previous chunk's actions; the switch is at the call
                # boundary (the call before ran the chunk before that; the second call follows a hold)
                self.jumps.append(float(np.mean(np.abs(out[:, 0] - self.last))))
        self.prev, self.last = new, out[:, -1]
        return out

    def metrics(self) -> dict[str, float]:
        """Per episode (the batch runs in lockstep): calls, stalled control steps and their share of
        the steps executed, and the mean chunk-boundary jump."""
        executed = self.calls * self.config.eval_execute
        return {
            "calls": self.calls,
            "stall_steps": self.stalls,
            "stall_fraction": self.stalls / executed if executed else 0.0,
            "boundary_jump": float(np.mean(self.jumps)) if self.jumps else 0.0,
        }


def compare(
    make_inner: Callable[[], Callable[..., Any]],
    *,
    task: str | Any = "dishes_in_sink",
    delay: int,
    execute: int,
    n_episodes: int = 8,
    horizon: int | None = None,
    modes: Sequence[Mode] = ("sync", "naive", "rtc"),
    tokenize: Callable | None = None,
    seed: int = 0,
    split: str = "eval",
    image_size: int | None = None,
) -> list[dict[str, Any]]:
    """Run the evaluator (host backend) once per mode on the same episodes; summary + latency metrics.

    `task`: a household task name (joint control, `household.make`) or a task object (e.g. the main
    job's end-effector task from `Preset.make_task`)."""
    from embodiments.sim import household
    from recipes import evaluate

    t = household.make(task) if isinstance(task, str) else task
    hold = list(range(3)) if t.robot.holonomic_base else []
    rows = []
    for mode in modes:
        lc = LatencyConfig(mode=mode, delay=delay, execute=execute)
        pol = DelayedPolicy(make_inner(), lc, hold_dims=hold)
        extra = {} if image_size is None else {"image_size": image_size}
        cfg = evaluate.EvalConfig(
            task=t.config.name, n_episodes=n_episodes, execute=lc.eval_execute, backend="host", seed=seed,
            horizon=horizon, video_episodes=0, split=split, **extra,
        )  # fmt: skip
        result = evaluate.run(cfg, pol, tokenize=tokenize, task=t)
        r = result["rubric"]
        per_episode = (np.asarray(r["points"]) / np.asarray(r["max_points"])).tolist()
        rows.append({"mode": mode, "delay": delay, "execute": execute, **evaluate.summarise(result),
                     **pol.metrics(), "progress_per_episode": per_episode})  # fmt: skip
    return rows
