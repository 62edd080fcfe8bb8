"""Where the device time goes: a profiler trace of a jitted call, summarised as a table of kernels.

    python benchmarks/profile.py                      # full-size pi05 on the GPU: sample_actions, infer
    python benchmarks/profile.py --config pi05-dummy --image-size 224   # CPU smoke run

Traces `--calls` calls of each compiled function with `jax.profiler`, reads the trace back
(`ProfileData.from_file`) and prints, per function: wall time per call, device busy time per call (the
sum of kernel durations on the device's streams; wall minus busy is launch / host overhead), and the
kernels that take the most time, grouped by kind (GEMM, attention, fusion, copy ...). Writes
benchmarks/results/profile_<platform><tag>.json.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import re
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import jax.random as jr

import pi05
from pi05.vla import prefill
from recipes import zoo

try:
    from benchmarks import common, inference
except ImportError:  # run as a script
    import common  # type: ignore[no-redef]
    import inference  # type: ignore[no-redef]

_KINDS = [
    ("gemm", re.compile(r"gemm|cublas|cutlass|matmul|dot|sm90_xmma|nvjet", re.I)),
    ("attention", re.compile(r"flash|fmha|cudnn|attention", re.I)),
    ("copy", re.compile(r"copy|memcpy|memset|transpose|dynamic.update.slice|concatenate", re.I)),
    ("reduce", re.compile(r"reduce|softmax|argmax", re.I)),
    ("fusion", re.compile(r"fusion|loop_|input_|elementwise", re.I)),
]


def kind_of(name: str) -> str:
    return next((k for k, pat in _KINDS if pat.search(name)), "other")


def device_events(trace_dir: Path) -> tuple[list[tuple[str, float]], list[str]]:
    """(kernel name, duration µs) of every event on the device planes' stream lines, and the line names.

    On the CPU backend, the XLA ops of the executor threads (their sum can exceed wall time: threads
    run in parallel)."""
    files = sorted(trace_dir.rglob("*.xplane.pb"))
    if not files:
        raise FileNotFoundError(f"no .xplane.pb under {trace_dir}")
    data = jax.profiler.ProfileData.from_file(str(files[-1]))
    streams, ops, lines = [], [], []
    on_cpu = not any(plane.name.startswith("/device:") for plane in data.planes)
    for plane in data.planes:
        if on_cpu and plane.name == "/host:CPU":
            # CPU backend: XLA's executor threads run the ops (thread-pool bookkeeping events excluded).
            for line in plane.lines:
                if line.name.startswith("tf_XLA"):
                    lines.append(f"{plane.name}:{line.name}")
                    ops += [
                        (ev.name, ev.duration_ns / 1e3)
                        for ev in line.events
                        if not ev.name.startswith(
                            ("Threadpool", "SlinkyThreadPool", "ThunkExecutor", "end: ")
                        )
                    ]
            continue
        if not plane.name.startswith("/device:"):
            continue
        for line in plane.lines:
            lines.append(f"{plane.name}:{line.name}")
            # Stream lines hold the kernels; the "XLA Ops" line repeats them at HLO-op level.
            evs = [(ev.name, ev.duration_ns / 1e3) for ev in line.events]
            if line.name.startswith("Stream"):
                streams += evs
            elif line.name == "XLA Ops":
                ops += evs
    return streams or ops, lines


def profile(fn, args, calls: int) -> dict:
    for _ in range(3):
        common.sync(fn(*args))
    t0 = time.perf_counter()
    for _ in range(calls):
        common.sync(fn(*args))
    wall = (time.perf_counter() - t0) / calls * 1e3
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            for _ in range(calls):
                common.sync(fn(*args))
        events, lines = device_events(Path(d))
    per_kernel = collections.defaultdict(lambda: [0.0, 0])
    per_kind = collections.defaultdict(float)
    for name, us in events:
        per_kernel[name][0] += us / calls
        per_kernel[name][1] += 1
        per_kind[kind_of(name)] += us / calls / 1e3
    busy = sum(v[0] for v in per_kernel.values()) / 1e3
    top = sorted(per_kernel.items(), key=lambda kv: -kv[1][0])[:25]
    return {
        "wall_ms": wall,
        "device_busy_ms": busy,
        "kernels_per_call": sum(v[1] for v in per_kernel.values()) / calls,
        "by_kind_ms": dict(sorted(per_kind.items(), key=lambda kv: -kv[1])),
        "top_kernels": [
            {"name": n[:110], "kind": kind_of(n), "ms_per_call": v[0] / 1e3, "count_per_call": v[1] / calls}
            for n, v in top
        ],
        "trace_lines": sorted(set(lines))[:20],
    }


def show(name: str, r: dict) -> None:
    print(
        f"\n== {name}: wall {r['wall_ms']:.2f} ms/call, device busy {r['device_busy_ms']:.2f} ms, "
        f"{r['kernels_per_call']:.0f} kernels/call",
        flush=True,
    )
    print("   by kind: " + ", ".join(f"{k} {v:.2f} ms" for k, v in r["by_kind_ms"].items()))
    for k in r["top_kernels"][:15]:
        print(f"   {k['ms_per_call']:7.3f} ms  x{k['count_per_call']:<5.0f} {k['kind']:<9} {k['name'][:90]}")
    if not r["top_kernels"]:
        print("   (no device stream events; trace lines: " + "; ".join(r["trace_lines"]) + ")")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--config", default="pi05")
    p.add_argument("--attn", default="xla", choices=["xla", "cudnn"])
    p.add_argument("--image-size", type=int, default=None)
    p.add_argument("--calls", type=int, default=5)
    p.add_argument("--subtask-tokens", type=int, default=12)
    p.add_argument("--no-unroll", action="store_true")
    p.add_argument("--skip-infer", action="store_true")
    p.add_argument("--tag", default="")
    args = p.parse_args()
    cfg = zoo.config(args.config)
    cfg = dataclasses.replace(cfg, dtype="bfloat16", attn_impl=args.attn, unroll=not args.no_unroll)
    if args.image_size:
        cfg = dataclasses.replace(cfg, vision=dataclasses.replace(cfg.vision, image_size=args.image_size))
    if args.config == "pi05":
        cfg = dataclasses.replace(cfg, max_token_len=200)
    print(
        f"device {common.device_name()}  config {cfg.name}  attn {args.attn}  unroll {cfg.unroll}", flush=True
    )
    model = inference.random_model(cfg, jnp.bfloat16)
    n_prompt = min(200, cfg.max_token_len)
    obs = inference.observation(cfg, 1, n_prompt)
    noise = jr.normal(jr.key(2), (1, cfg.action_horizon, cfg.action_dim), jnp.float32)
    fns = {
        "sample_actions": jax.jit(lambda m, o, n: pi05.sample_actions(m, o, noise=n, num_steps=10)),
        "prefill": jax.jit(lambda m, o, n: prefill(m, o)[2]),
    }
    if not args.skip_infer:
        k = args.subtask_tokens
        fns["infer"] = jax.jit(
            lambda m, o, n: pi05.infer(m, o, max_subtask_tokens=k, eos_id=-1, noise=n, num_steps=10).actions
        )
    results = {"config": cfg.name, "attn": args.attn, "unroll": cfg.unroll}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        compiled = fn.lower(model, obs, noise).compile()
        print(f"{name}: compiled in {time.perf_counter() - t0:.1f} s", flush=True)
        results[name] = r = profile(compiled, (model, obs, noise), args.calls)
        r["compile_s"] = time.perf_counter() - t0
        show(name, r)
        common.save(f"profile_{jax.devices()[0].platform}{args.tag}", results)
    print("saved", common.save(f"profile_{jax.devices()[0].platform}{args.tag}", results))


if __name__ == "__main__":
    main()
