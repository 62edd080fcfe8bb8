"""Simulation throughput: env-steps/s, policy-in-the-loop episodes/hour, images, the 1000-episode goal.

    python benchmarks/sim.py --part cpu                  # this machine: C MuJoCo, host backend, MJX batch 8
    python benchmarks/sim.py --part gpu                  # accelerator: MJX at batch 1024, 4096, 64, 1
    bash benchmarks/sim_gpu.sh                           # the same on a bare GPU machine (installs .whl)
    python benchmarks/sim.py --part gpu --batches 1 8 --quick   # smoke test of the GPU part on a CPU

Terms. An env-step is one physics step of one environment (`timestep`, ~10 ms); a control step is
`substeps` of them at the robot's control rate. "Plain MuJoCo" is `mujoco.mj_step` on the same
compiled scene in a Python loop. Per MJX batch one jitted function `block` runs K policy chunks
(`lax.scan` over chunks, then over the `execute` actions of a chunk, `vmap` over environments); a
traced flag picks, per call, either the policy (ray-cast images of both cameras + the policy call)
or "hold the current pose" (physics only, no images). One compile per batch shape serves both the
env-steps/s and the episodes/hour measurement; episodes run `ceil(chunks / K)` such calls.

Policy (`--policy`): `vla` (default) is the pi05-dummy VLA of recipes/zoo.py (random weights, SigLIP
"mu" at the sim's image size with 4 patches per camera, Gemma "dummy" backbone and expert, 10 flow
steps, a fixed dummy prompt), called once per 10-action chunk; its output moves the joints a little
around the current pose. `random` is recipes.evaluate.random_policy. The goal run is the batch-1024
full-length evaluation (1024 >= 1000 episodes), timed without and with compiles.

Results are written to benchmarks/results/sim_<part>.json after every measurement (a timeout still
leaves numbers); `--budget-s` skips what would start after that many seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import platform
import subprocess
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # read when mujoco first makes a GL context
ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # runs from a checkout without the project installed

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from embodiments.sim import host, household  # noqa: E402
from embodiments.sim.tasks import Task  # noqa: E402

EXECUTE = 10  # actions per policy call, run open loop


class Results:
    """A dict that rewrites its JSON file on every update."""

    def __init__(self, path: pathlib.Path, **meta):
        self.path, self.data, self.t0 = path, dict(meta), time.perf_counter()
        path.parent.mkdir(parents=True, exist_ok=True)
        self.save()

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def __setitem__(self, key: str, value) -> None:
        self.data[key] = value
        self.data["elapsed_s"] = round(self.elapsed(), 1)
        self.save()
        print(f"[{self.elapsed():6.1f}s] {key} = {json.dumps(value)}", flush=True)

    def save(self) -> None:
        self.path.write_text(json.dumps(self.data, indent=1))


def plain_mujoco(task: Task, seconds: float) -> float:
    """env-steps/s of `mj_step` on the task's compiled scene in a Python loop, one thread."""
    m = task.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_step(m, d)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(100):
            mujoco.mj_step(m, d)
        n += 100
    return n / (time.perf_counter() - t0)


# ----- policies ------------------------------------------------------------------------------------


def make_policy(task: Task, kind: str):
    """(params, policy(params, obs, state, key) -> chunk [B, EXECUTE, A]) for use inside jit."""
    if kind == "random":
        from recipes import evaluate

        rnd = evaluate.random_policy(task, horizon=EXECUTE)
        return None, lambda params, obs, state, key: rnd(obs, key)
    if kind != "vla":
        raise ValueError(f"--policy: expected 'vla' or 'random', got {kind!r}")
    import equinox as eqx

    import pi05
    from recipes import zoo

    size = task.config.image_size
    base = zoo.PI05_DUMMY
    cfg = dataclasses.replace(
        base,
        name="pi05-dummy-sim",
        cameras=task.cameras,
        vision=dataclasses.replace(base.vision, image_size=size, patch_size=size // 2),
        action_horizon=EXECUTE,
    )
    params, static = eqx.partition(zoo.build(cfg, key=jax.random.key(0)), eqx.is_array)
    a = task.action_dim

    def policy(params, obs, state, key):
        model = eqx.combine(params, static)
        b, s = obs["state"].shape
        o = pi05.Observation.make(
            obs["images"],
            jnp.pad(obs["state"], ((0, 0), (0, cfg.state_dim - s))),
            jnp.ones((b, cfg.max_token_len), jnp.int32),  # a fixed dummy prompt
        )
        out = pi05.sample_actions(model, o, key=key, num_steps=10)[:, :, :a]
        hold = jax.vmap(task.hold_action)(state.data)
        return hold[:, None, :] + 0.05 * out

    return params, policy


# ----- the MJX loop --------------------------------------------------------------------------------


class Resetter:
    """`vmap(task.reset)` compiled once for `chunk` episodes; any batch is ceil(b / chunk) calls.

    MJX's reset (`mjx.forward`) compiles as slowly as the step, so one shape serves every batch.
    """

    def __init__(self, task: Task, chunk: int):
        self.chunk = chunk
        keys = jax.random.split(jax.random.key(0), chunk)
        t0 = time.perf_counter()
        self.fn = jax.jit(jax.vmap(task.reset)).lower(keys).compile()
        self.compile_s = time.perf_counter() - t0

    def __call__(self, key, batch: int):
        n = math.ceil(batch / self.chunk)
        keys = jax.random.split(key, n * self.chunk).reshape(n, self.chunk)
        parts = [self.fn(keys[i]) for i in range(n)]
        state = parts[0] if n == 1 else jax.tree.map(lambda *x: jnp.concatenate(x), *parts)
        return jax.tree.map(lambda x: x[:batch], state) if n * self.chunk != batch else state


class Batch:
    """The compiled K-chunk block of one batch size (compiled once, ahead of time, timed)."""

    def __init__(self, task: Task, batch: int, policy, params, horizon: int, resetter: Resetter):
        self.task, self.batch, self.params = task, batch, params
        self.n_chunks = math.ceil(horizon / EXECUTE)
        self.k = max(d for d in range(1, 9) if self.n_chunks % d == 0)  # chunks per call
        self.calls = self.n_chunks // self.k

        def block(params, state, keys, use_policy):
            def chunk_step(state, key):
                def act_policy():
                    return policy(params, jax.vmap(task.observe)(state), state, key)[:, :EXECUTE]

                def act_hold():
                    h = jax.vmap(task.hold_action)(state.data)
                    return jnp.broadcast_to(h[:, None, :], (batch, EXECUTE, h.shape[-1]))

                chunk = jax.lax.cond(use_policy, act_policy, act_hold)

                def act(s, action):
                    return jax.vmap(task.step)(s, action), None

                return jax.lax.scan(act, state, jnp.swapaxes(chunk, 0, 1))[0], None

            return jax.lax.scan(chunk_step, state, keys)[0]

        self.reset = resetter
        state = resetter(jax.random.key(0), batch)
        t0 = time.perf_counter()
        lowered = jax.jit(block).lower(params, state, self._keys(0), jnp.asarray(True))
        self.trace_s = time.perf_counter() - t0
        self.block = lowered.compile()
        self.block_compile_s = time.perf_counter() - t0 - self.trace_s
        self.rubric = jax.jit(jax.vmap(task.rubric)).lower(state).compile()  # not inside the timing

    def _keys(self, call: int):
        return jax.random.split(jax.random.fold_in(jax.random.key(1), call), self.k)

    def env_steps_per_s(self, state) -> float:
        """Physics only (hold actions, no images): one block call after a warm-up call."""
        jax.block_until_ready(self.block(self.params, state, self._keys(0), jnp.asarray(False)))
        t0 = time.perf_counter()
        jax.block_until_ready(self.block(self.params, state, self._keys(0), jnp.asarray(False)))
        dt = time.perf_counter() - t0
        return self.batch * self.k * EXECUTE * self.task.substeps / dt

    def episodes(self, seed: int) -> tuple[float, dict]:
        """Seconds for `batch` full episodes (reset, images, policy, physics, rubric) and the rubric."""
        t0 = time.perf_counter()
        state = self.reset(jax.random.key(seed), self.batch)
        for c in range(self.calls):
            state = self.block(self.params, state, self._keys(c), jnp.asarray(True))
        rub = jax.tree.map(np.asarray, self.rubric(state))
        dt = time.perf_counter() - t0
        if np.asarray(state.nan_actions).sum():
            raise ValueError(f"policy produced non-finite actions in {int(state.nan_actions.sum())} steps")
        return dt, rub


def mjx_batch(res: Results, task: Task, b: int, policy, params, horizon: int, goal: bool, resetter) -> None:
    tag = f"mjx_batch{b}"
    print(f"compiling batch {b} ...", flush=True)
    bt = Batch(task, b, policy, params, horizon, resetter)
    res[f"{tag}_compile_s"] = {"block_trace": round(bt.trace_s, 1), "block": round(bt.block_compile_s, 1)}
    state = bt.reset(jax.random.key(0), b)
    res[f"{tag}_env_steps_per_s"] = bt.env_steps_per_s(state)
    if b <= 64:  # warm-up; large batches are warm from the block calls above (and costly)
        bt.episodes(seed=1)
    dt, rub = bt.episodes(seed=2)
    res[f"{tag}_episodes_per_hour"] = 3600.0 * b / dt
    res[f"{tag}_episode_batch_s"] = dt
    if goal:
        compile_s = resetter.compile_s + bt.trace_s + bt.block_compile_s
        res["goal_1000_episodes"] = {
            "episodes": b,
            "control_steps": bt.calls * bt.k * EXECUTE,
            "policy_calls_per_episode": bt.n_chunks,
            "seconds": dt,
            "seconds_with_compile": dt + compile_s,
            "under_5_minutes": dt < 300.0,
            "mean_points": float(rub["points"].mean()),
        }


# ----- images --------------------------------------------------------------------------------------

RENDER_CHILD = """
import json, sys, time
sys.path.insert(0, {root!r})
out = {{}}
try:
    import jax, mujoco, numpy as np
    from embodiments.sim import household
    t = household.make({task!r}, image_size={size})
    layout, qpos, _ = jax.tree.map(np.asarray, jax.jit(t.initial)(jax.random.key(0)))
    m = t.mj_model
    m.body_pos[:], m.geom_size[:], m.geom_rgba[:] = layout.body_pos, layout.geom_size, layout.geom_rgba
    d = mujoco.MjData(m); d.qpos[:] = qpos; mujoco.mj_forward(m, d)
    def fps(shadowsize):
        m.vis.quality.shadowsize = shadowsize  # read when the GL context is made
        r = mujoco.Renderer(m, {size}, {size})
        for cam in t.cameras:  # the first frame of a context compiles shaders
            r.update_scene(d, camera=cam); r.render()
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < {seconds}:
            for cam in t.cameras:
                r.update_scene(d, camera=cam); img = r.render(); n += 1
        return n / (time.perf_counter() - t0), float(img.mean())
    shadow = int(m.vis.quality.shadowsize)
    f_shadow, _ = fps(shadow)
    f_plain, mean = fps(0)
    out = {{"frames_per_s": f_plain, "frames_per_s_with_shadows": f_shadow, "shadowsize": shadow,
            "mean_pixel": mean}}
except Exception as e:
    out = {{"error": type(e).__name__ + ": " + str(e)[:400]}}
print("RESULT " + json.dumps(out))
"""


def mujoco_renderer(task: str, size: int, gl: str, seconds: float) -> dict:
    """`mujoco.Renderer` frames/s with MUJOCO_GL=`gl`, in a child process (GL backends are per process):
    without shadows (like the ray caster) and with the model's default shadow map."""
    code = RENDER_CHILD.format(root=str(ROOT), task=task, size=size, seconds=seconds)
    env = {**os.environ, "MUJOCO_GL": gl, "PYOPENGL_PLATFORM": "" if gl == "glfw" else gl}
    try:
        p = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120, check=False
        )
    except subprocess.TimeoutExpired:
        return {"error": "timed out after 120 s"}
    line = [x for x in p.stdout.splitlines() if x.startswith("RESULT ")]
    return json.loads(line[-1][7:]) if line else {"error": (p.stderr or p.stdout)[-400:]}


def ray_images(task: Task, resetter: Resetter) -> dict:
    """Frames/s of the jitted, vmapped `mjx.ray` images (all cameras) of `resetter.chunk` episodes."""
    batch = resetter.chunk
    state = resetter(jax.random.key(0), batch)
    fn = jax.jit(jax.vmap(task.images))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(state))
    compile_s = time.perf_counter() - t0
    reps = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < 1.0 or reps < 3:
        jax.block_until_ready(fn(state))
        reps += 1
    dt = (time.perf_counter() - t0) / reps
    return {"batch": batch, "frames_per_s": batch * len(task.cameras) / dt, "compile_s": compile_s}


def renderers(res: Results, task: Task, gls: tuple[str, ...], resetter: Resetter, seconds: float) -> None:
    size = task.config.image_size
    res["render_image_size"] = size
    res["render_ray_mjx"] = ray_images(task, resetter)
    for gl in gls:
        res[f"render_mujoco_renderer_{gl}"] = mujoco_renderer(task.config.name, size, gl, seconds)


# ----- parts ---------------------------------------------------------------------------------------


def host_backend(res: Results, task: Task, b: int, policy, params, horizon: int) -> None:
    """C MuJoCo physics (embodiments/sim/host.py) with the jitted observation and policy."""
    sim = host.HostSim(task)
    s = sim.reset(jax.random.split(jax.random.key(0), b))
    a = np.asarray(jax.vmap(task.hold_action)(s.data))
    sim.step(s, a)
    t0 = time.perf_counter()
    for _ in range(20):
        s = sim.step(s, a)
    res[f"host_batch{b}_env_steps_per_s"] = b * 20 * task.substeps / (time.perf_counter() - t0)
    act = jax.jit(lambda p, s, k: policy(p, jax.vmap(task.observe)(s), s, k))

    def episode(n_chunks: int) -> float:
        t0 = time.perf_counter()
        s = sim.reset(jax.random.split(jax.random.key(1), b))
        for c in range(n_chunks):
            chunk = np.asarray(act(params, s, jax.random.key(c)))
            for j in range(EXECUTE):
                s = sim.step(s, chunk[:, j])
        return time.perf_counter() - t0

    episode(1)  # compiles the observation and the policy
    n = math.ceil(horizon / EXECUTE)
    res[f"host_batch{b}_episodes_per_hour"] = 3600.0 * b / episode(n)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", default="cpu", choices=["cpu", "gpu"])
    ap.add_argument("--task", default="dishes_in_sink", choices=household.names())
    ap.add_argument("--batches", type=int, nargs="+", default=None, help="MJX batch sizes, in run order")
    ap.add_argument("--policy", default="vla", choices=["vla", "random"])
    ap.add_argument("--quick", action="store_true", help="20 control steps per episode, short timings")
    ap.add_argument("--budget-s", type=float, default=None, help="start nothing new after this many s")
    ap.add_argument("--out", default=None, help="results JSON (default benchmarks/results/sim_<part>.json)")
    args = ap.parse_args()
    gpu = args.part == "gpu"
    batches = args.batches or ([1024, 4096, 64, 1] if gpu else [8])
    budget = args.budget_s or (420.0 if gpu else 1200.0)
    out = pathlib.Path(args.out or ROOT / "benchmarks" / "results" / f"sim_{args.part}.json")
    task = household.make(args.task)
    horizon = 2 * EXECUTE if args.quick else task.config.horizon
    dev = jax.devices()[0]
    res = Results(
        out,
        command="python benchmarks/sim.py " + " ".join(sys.argv[1:]),
        device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        host=f"{platform.node()} ({os.cpu_count()} cpus)",
        jax=jax.__version__,
        mujoco=mujoco.__version__,
        task=args.task,
        robot=task.robot.name,
        control_hz=1.0 / (task.substeps * float(task.mj_model.opt.timestep)),
        substeps=task.substeps,
        timestep_s=float(task.mj_model.opt.timestep),
        horizon_control_steps=horizon,
        execute=EXECUTE,
        policy=args.policy,
        image_size=task.config.image_size,
        cameras=list(task.cameras),
    )
    with jax.numpy_dtype_promotion("standard"):
        res["plain_mujoco_env_steps_per_s"] = plain_mujoco(task, 1.0 if args.quick else 3.0)
        params, policy = make_policy(task, args.policy)
        print("compiling reset ...", flush=True)
        resetter = Resetter(task, min(64, max(batches)))
        res["mjx_reset_compile_s"] = {"batch": resetter.chunk, "seconds": round(resetter.compile_s, 1)}
        gls = ("egl",) if gpu else ("egl", "osmesa")
        renderers(res, task, gls, resetter, seconds=0.5 if args.quick else 2.0)
        if not gpu:
            host_backend(res, task, 8, policy, params, horizon)
        for i, b in enumerate(batches):
            if res.elapsed() > budget:
                res[f"mjx_batch{b}_skipped"] = f"time budget {budget:.0f} s spent"
                continue
            goal = b == 1024 or (args.quick and i == 0)
            mjx_batch(res, task, b, policy, params, horizon, goal, resetter)
    res["done"] = True
    print(json.dumps(res.data, indent=1), flush=True)


if __name__ == "__main__":
    main()
