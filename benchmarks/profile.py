"""Where the device time goes: a profiler trace of a jitted call, summarised as a table of kernels.

    python benchmarks/profile.py                      # full-size pi05 on the GPU: sample_actions, infer
    python benchmarks/profile.py --config pi05-dummy --image-size 224   # CPU smoke run
    python benchmarks/profile.py --layers unstacked,stacked --budget-s 120   # before / after, one call

Traces `--calls` calls of each compiled function with `jax.profiler`, reads the trace back
(`ProfileData.from_file`) and prints, per function: wall time per call, device busy time per call (the
sum of kernel durations on the device's streams; wall minus busy is launch / host overhead), and the
kernels that take the most time, grouped by kind (GEMM, attention, fusion, copy ...), and the weight
copies XLA compiled in (`pi05.hlo_audit` on the optimised HLO: slices of stacked weights, once per call
and inside loops once per iteration). `--layers`: the layer layout(s) to run — `unstacked`
(`pi05.unstack_layers`, the default with unrolling: every layer's weights in their own buffers) and/or
`stacked` (the `[L, ...]` training layout, sliced per layer). Writes
benchmarks/results/profile_<platform><tag>.json (keys `<fn>` for the first layout, `<fn>[<layout>]` after).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import itertools
import re
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import jax.random as jr

import pi05
from pi05 import hlo_audit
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


def load_trace(trace_dir: Path):
    """The `jax.profiler.ProfileData` of the last trace written under ``trace_dir``."""
    files = sorted(trace_dir.rglob("*.xplane.pb"))
    if not files:
        raise FileNotFoundError(f"no .xplane.pb under {trace_dir}")
    return jax.profiler.ProfileData.from_file(str(files[-1]))


def device_events(trace_dir: Path) -> tuple[list[tuple[str, float]], list[str]]:
    """(kernel name, duration µs) of every event on the device planes' stream lines, and the line names.

    On the CPU backend, the XLA ops of the executor threads (their sum can exceed wall time: threads
    run in parallel)."""
    data = load_trace(trace_dir)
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


def stream_events(trace_dir: Path) -> list[tuple[float, float, str]]:
    """(start ns, duration ns, name) of every kernel on the device planes' stream lines (`timeline`)."""
    return [
        (ev.start_ns, ev.duration_ns, ev.name)
        for plane in load_trace(trace_dir).planes
        if plane.name.startswith("/device:")
        for line in plane.lines
        if line.name.startswith("Stream")
        for ev in line.events
    ]


def timeline(timed: list[tuple[float, float, str]], calls: int, top: int = 8) -> dict:
    """Where a call's device sits idle: the traced kernels in start order, split into ``calls`` equal
    runs, and per call the span (first start to last end), the idle time between kernels by size
    and the largest gaps with the kernels on either side (a host sync or a slow launch shows here)."""
    if not timed or calls < 1:
        return {}
    ev = sorted(timed)
    k = len(ev) // calls
    spans, idle = [], collections.Counter()
    gaps = []
    for c in range(calls):
        run = ev[c * k : (c + 1) * k]
        end = run[0][0] + run[0][1]
        spans.append((max(s + d for s, d, _ in run) - run[0][0]) / 1e6)
        for (s0, d0, n0), (s1, d1, n1) in itertools.pairwise(run):
            g = (s1 - max(end, s0 + d0)) / 1e3  # µs with no kernel running
            end = max(end, s1 + d1)
            if g <= 0:
                continue
            b = "<2us" if g < 2 else "2-10us" if g < 10 else "10-100us" if g < 100 else ">100us"
            idle[b] += g / calls / 1e3
            if g >= 10:
                gaps.append((g, n0[:60], n1[:60]))
    gaps.sort(reverse=True)
    return {
        "span_ms": sorted(spans)[len(spans) // 2],
        "idle_ms_by_gap": dict(idle),
        "largest_gaps": [{"us": round(g, 1), "after": a, "before": b} for g, a, b in gaps[:top]],
    }


def dispatch_ms(fn, args, calls: int = 20) -> float:
    """Median host time for a call to return (not synchronised): argument handling and launch."""
    ts = []
    for _ in range(calls):
        t0 = time.perf_counter()
        out = fn(*args)
        ts.append((time.perf_counter() - t0) * 1e3)
        common.sync(out)
    return sorted(ts)[len(ts) // 2]


def host_events(trace_dir: Path, top: int = 12) -> list[dict]:
    """The host planes' costliest event names in a trace (XLA's runtime: executable launch, thunks,
    command-buffer updates), total µs each; on a GPU run the host's share of a call shows here."""
    tot = collections.Counter()
    for plane in load_trace(trace_dir).planes:
        if plane.name.startswith("/device:"):
            continue
        for line in plane.lines:
            for ev in line.events:
                if not ev.name.startswith("$"):  # Python frames (the profiler's own calls lead them)
                    tot[ev.name[:80]] += ev.duration_ns / 1e3
    return [{"name": n, "us": round(us, 1)} for n, us in tot.most_common(top)]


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
    r = summarise(events, lines, calls, wall)
    # The timeline from a trace of one call (the device's idle time inside it, and the host's events).
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            common.sync(fn(*args))
        r["timeline"] = timeline(stream_events(Path(d)), 1)
        r["host_events_us"] = host_events(Path(d))
    r["dispatch_ms"] = dispatch_ms(fn, args)
    return r


def summarise(events: list[tuple[str, float]], lines: list[str], calls: int, wall_ms: float) -> dict:
    """Per call: device busy time, kernels, time by kind and the 25 costliest kernels of a trace of
    ``calls`` calls (`device_events`); ``wall_ms`` is the untraced wall time per call."""
    per_kernel = collections.defaultdict(lambda: [0.0, 0])
    per_kind = collections.defaultdict(float)
    for name, us in events:
        per_kernel[name][0] += us / calls
        per_kernel[name][1] += 1
        per_kind[kind_of(name)] += us / calls / 1e3
    busy = sum(v[0] for v in per_kernel.values()) / 1e3
    top = sorted(per_kernel.items(), key=lambda kv: -kv[1][0])[:25]
    return {
        "wall_ms": wall_ms,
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
    tl = r.get("timeline") or {}
    if tl:
        print(
            f"   device span {tl['span_ms']:.2f} ms/call, "
            f"host dispatch {r.get('dispatch_ms', float('nan')):.2f} ms; "
            "idle between kernels: " + ", ".join(f"{k} {v:.2f} ms" for k, v in tl["idle_ms_by_gap"].items())
        )
        for g in tl["largest_gaps"][:5]:
            print(f"   gap {g['us']:8.1f} us  after {g['after']}  before {g['before']}")
        for h in r.get("host_events_us", [])[:8]:
            print(f"   host {h['us']:9.1f} us  {h['name']}")
    print("   by kind: " + ", ".join(f"{k} {v:.2f} ms" for k, v in r["by_kind_ms"].items()))
    copies = r.get("weight_copies") or {}
    print(
        "   weight copies in the HLO: "
        + (", ".join(f"{k} x{v['count']} {v['mb']:.1f} MB" for k, v in copies.items()) or "none")
    )
    for k in r["top_kernels"][:15]:
        print(f"   {k['ms_per_call']:7.3f} ms  x{k['count_per_call']:<5.0f} {k['kind']:<9} {k['name'][:90]}")
    if not r["top_kernels"]:
        print("   (no device stream events; trace lines: " + "; ".join(r["trace_lines"]) + ")")


def weight_copies(compiled) -> dict:
    """Count / MB of the weight copies in the compiled HLO, per kind (see `pi05.hlo_audit`)."""
    text = compiled.as_text()
    if not text:
        return {}
    summ = hlo_audit.summary(hlo_audit.weight_copies(text, prefix="m."))
    return {k: {"count": v["count"], "mb": v["bytes"] / 2**20} for k, v in summ.items()}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--config", default="pi05")
    p.add_argument("--attn", default="xla", choices=["xla", "cudnn", "pallas"])
    p.add_argument("--image-size", type=int, default=None)
    p.add_argument("--calls", type=int, default=5)
    p.add_argument("--subtask-tokens", type=int, default=12)
    p.add_argument("--no-unroll", action="store_true")
    p.add_argument("--skip-infer", action="store_true")
    p.add_argument("--fns", default="sample_actions,prefill,infer", help="comma list, in this order")
    p.add_argument("--layers", default=None, help="unstacked,stacked (default: unstacked when unrolled)")
    p.add_argument("--budget-s", type=float, default=None, help="skip what starts after this many seconds")
    p.add_argument("--jit-dispatch", action="store_true", help="also time the call through jax.jit")
    p.add_argument(
        "--conv-stem",
        action="store_true",
        help="SigLIP's patch embedding as the convolution (before session 24)",
    )
    p.add_argument("--tag", default="")
    args = p.parse_args()
    start = time.perf_counter()
    if args.conv_stem:
        common.use_conv_stem()
    layouts = (args.layers or ("stacked" if args.no_unroll else "unstacked")).split(",")
    if set(layouts) - {"stacked", "unstacked"}:
        raise ValueError(f"--layers: expected a comma list of stacked / unstacked, got {args.layers!r}")
    cfg = zoo.config(args.config)
    cfg = dataclasses.replace(cfg, dtype="bfloat16", attn_impl=args.attn, unroll=not args.no_unroll)
    if args.image_size:
        cfg = dataclasses.replace(cfg, vision=dataclasses.replace(cfg.vision, image_size=args.image_size))
    if args.config == "pi05":
        cfg = dataclasses.replace(cfg, max_token_len=200)
    print(
        f"device {common.device_name()}  config {cfg.name}  attn {args.attn}  unroll {cfg.unroll}  "
        f"layers {layouts}",
        flush=True,
    )
    stacked = inference.random_model(cfg, jnp.bfloat16)
    n_prompt = min(200, cfg.max_token_len)
    obs = inference.observation(cfg, 1, n_prompt)
    noise = jr.normal(jr.key(2), (1, cfg.action_horizon, cfg.action_dim), jnp.float32)
    k = args.subtask_tokens
    all_fns = {
        "sample_actions": lambda m, o, n: pi05.sample_actions(m, o, noise=n, num_steps=10),
        "prefill": lambda m, o, n: prefill(m, o)[2],
        "infer": lambda m, o, n: (
            pi05.infer(m, o, max_subtask_tokens=k, eos_id=-1, noise=n, num_steps=10).actions
        ),
    }
    names = [f for f in args.fns.split(",") if not (args.skip_infer and f == "infer")]
    if set(names) - set(all_fns):
        raise ValueError(f"--fns: expected names from {sorted(all_fns)}, got {args.fns!r}")
    results = {"config": cfg.name, "attn": args.attn, "unroll": cfg.unroll, "layers": layouts}
    # Unstacked: once, eagerly (a one-off copy of the layer weights into per-layer buffers).
    models = {lay: pi05.unstack_layers(stacked) if lay == "unstacked" else stacked for lay in layouts}
    # Function-major: each function's layouts back to back, so a --budget-s cut keeps matched pairs.
    for name in names:
        for j, layout in enumerate(layouts):
            key = name if j == 0 else f"{name}[{layout}]"
            if args.budget_s is not None and time.perf_counter() - start > args.budget_s:
                print(f"{key}: skipped (past --budget-s {args.budget_s:.0f} s)", flush=True)
                results.setdefault("skipped", []).append(key)
                continue
            model = models[layout]
            t0 = time.perf_counter()
            compiled = jax.jit(all_fns[name]).lower(model, obs, noise).compile()
            print(f"{key}: compiled in {time.perf_counter() - t0:.1f} s", flush=True)
            results[key] = r = profile(compiled, (model, obs, noise), args.calls)
            r["compile_s"] = time.perf_counter() - t0
            if args.jit_dispatch:  # the same function through jax.jit's C++ dispatch (a second compile)
                jitted = jax.jit(all_fns[name])
                common.sync(jitted(model, obs, noise))
                r["jit_dispatch_ms"] = dispatch_ms(jitted, (model, obs, noise))
                r["jit_wall_ms"] = common.timeit(jitted, model, obs, noise, iters=10)["median_ms"]
                print(
                    f"   jax.jit call: dispatch {r['jit_dispatch_ms']:.2f} ms, wall {r['jit_wall_ms']:.2f} ms"
                )
            r["layers"] = layout
            r["weight_copies"] = weight_copies(compiled)
            show(key, r)
            common.save(f"profile_{jax.devices()[0].platform}{args.tag}", results)
    print("saved", common.save(f"profile_{jax.devices()[0].platform}{args.tag}", results))


if __name__ == "__main__":
    main()
