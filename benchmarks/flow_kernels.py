"""The flow step's GEMMs at batch 1: XLA's kernels against the split-K Pallas kernel (`pi05.nn.skinny`).

    python benchmarks/flow_kernels.py                     # on the GPU: GEMM table, config sweep, layer stack
    python benchmarks/flow_kernels.py --quick             # CPU smoke run (interpreted kernel, tiny sweep)
    XLA_FLAGS=--xla_gpu_exhaustive_tiling_search=true python benchmarks/flow_kernels.py --xla-only --tag _exh

Each of π0.5's expert GEMMs at batch 1 multiplies 50 rows by one layer's weight; 18 layers' worth of
one shape run in one jitted call (distinct weights, as the layers are), timed synchronised, and the
time per GEMM is set against the weight read at the copy bandwidth measured in the same call. Then a
whole flow step (18 expert layers: adaRMS norms, fused QKV, attention over 1 018 keys in the model's
rounded buffer, O, the GeGLU MLP) with XLA's GEMMs, with the kernel's, and with XLA's GEMMs and the
split-KV Pallas attention. `benchmarks/flow_parts.py` times the attention's variants alone.
Writes benchmarks/results/flow_kernels_<platform><tag>.json.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import jax.random as jr

from pi05.nn.attention import attend
from pi05.nn.pallas_attention import KEY_BLOCK, flow_attention
from pi05.nn.skinny import skinny_partials

try:
    from benchmarks import common
    from benchmarks import profile as bprofile
except ImportError:  # run as a script
    import profile as bprofile  # type: ignore[no-redef]  # benchmarks/profile.py (first on sys.path)

    import common  # type: ignore[no-redef]

ROWS, LAYERS, WIDTH, MLP, HEADS, HEAD_DIM, PREFIX = 50, 18, 1024, 4096, 8, 256, 968
SHAPES = {  # the expert's GEMMs per layer: (K, N)
    "qkv": (WIDTH, (HEADS + 2) * HEAD_DIM),
    "o": (HEADS * HEAD_DIM, WIDTH),
    "gate_up": (WIDTH, 2 * MLP),
    "down": (MLP, WIDTH),
}


def device_us(fn, args, calls: int = 3) -> float:
    """Device time per call (µs): the kernels' durations in a trace of `calls` calls, summed.

    Wall time would mostly measure the launch of a call this small (~0.4 ms for 18 GEMMs)."""
    return sum(device_by_kernel(fn, args, calls).values())


def device_by_kernel(fn, args, calls: int = 3) -> dict[str, float]:
    """Device µs per call by kernel name (summed over its launches), largest first."""
    for _ in range(2):
        common.sync(fn(*args))
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            for _ in range(calls):
                common.sync(fn(*args))
        events, _ = bprofile.device_events(Path(d))
    out: dict[str, float] = {}
    for name, us in events:
        out[name[:60]] = out.get(name[:60], 0.0) + us / calls
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def weights(k: int, n: int, layers: int, seed: int = 0) -> list:
    return [jr.normal(jr.key(seed + i), (k, n), jnp.bfloat16) * k**-0.5 for i in range(layers)]


def xla_mm(x, w):
    return jnp.dot(x, w, preferred_element_type=jnp.float32)


def kernel_mm(cfg, interpret):
    def mm(x, w):
        return skinny_partials(x, w, interpret=interpret, **cfg).sum(0)

    return mm


def gemm_chain(mm):
    return jax.jit(lambda x, ws: [mm(x, w).astype(x.dtype) for w in ws])


def kernel_chain(cfg, interpret):
    """The kernel's float32 partials as they come (in a layer XLA adds them inside the next fusion)."""
    return jax.jit(lambda x, ws: [skinny_partials(x, w, interpret=interpret, **cfg) for w in ws])


def configs(quick: bool):
    if quick:
        return [dict(block_n=64, block_k=128, split=2, num_warps=4, num_stages=2)]
    out = []
    for bn, split, bk, warps, stages in itertools.product((32, 64, 128), (1, 2, 4, 8), (64, 128), (4,), (3,)):
        out.append(dict(block_n=bn, block_k=bk, split=split, num_warps=warps, num_stages=stages))
    return out


def fits(cfg, k, n):
    return n % cfg["block_n"] == 0 and k % cfg["split"] == 0 and (k // cfg["split"]) % cfg["block_k"] == 0


def layer_params(layers: int, seed: int = 0) -> list[dict]:
    out = []
    for i in range(layers):
        ks = jr.split(jr.key(100 + seed + i), 4)
        out.append(
            {
                name: jr.normal(kk, SHAPES[name], jnp.bfloat16) * SHAPES[name][0] ** -0.5
                for kk, name in zip(ks, SHAPES, strict=True)
            }
        )
    return out


def ada(x, mod):
    scale, shift, gate = jnp.split(mod, 3, axis=-1)
    xf = x.astype(jnp.float32)
    y = xf * jax.lax.rsqrt(jnp.mean(xf * xf, axis=-1, keepdims=True) + 1e-6)
    return (y * (1 + scale) + shift).astype(x.dtype), gate


def flow_step(mm, x, params, mods, caches, cos, sin, att=attend):
    """One Euler step's 18 expert layers (batch 1, `ROWS` tokens) over per-layer prefix caches;
    `mm` the GEMM, `att` the attention (`attend`'s signature)."""
    slots = caches[0][0].shape[0]  # the model's flow buffer: prefix + expert keys, rounded up
    mask = jnp.broadcast_to(jnp.arange(slots) < PREFIX + ROWS, (1, ROWS, slots))
    for p, (ma, mf), (ck, cv) in zip(params, mods, caches, strict=True):
        h, g1 = ada(x, ma)
        y = mm(h, p["qkv"])
        q = y[:, : HEADS * HEAD_DIM].reshape(ROWS, HEADS, HEAD_DIM)
        k = y[:, HEADS * HEAD_DIM : (HEADS + 1) * HEAD_DIM].reshape(ROWS, 1, HEAD_DIM)
        v = y[:, (HEADS + 1) * HEAD_DIM :].reshape(ROWS, 1, HEAD_DIM).astype(jnp.bfloat16)
        q = ((q * cos[:, None] + jnp.roll(q, 1, -1) * sin[:, None]) * HEAD_DIM**-0.5).astype(jnp.bfloat16)
        k = (k * cos[:, None] + jnp.roll(k, 1, -1) * sin[:, None]).astype(jnp.bfloat16)
        kk = jax.lax.dynamic_update_slice(ck, k, (PREFIX, 0, 0))
        vv = jax.lax.dynamic_update_slice(cv, v, (PREFIX, 0, 0))
        a = att(q[None], kk[None], vv[None], mask)[0].reshape(ROWS, HEADS * HEAD_DIM)
        x = (x.astype(jnp.float32) + mm(a, p["o"]) * g1).astype(jnp.bfloat16)
        h, g2 = ada(x, mf)
        gu = mm(h, p["gate_up"])
        act = (jax.nn.gelu(gu[:, :MLP], approximate=True) * gu[:, MLP:]).astype(jnp.bfloat16)
        x = (x.astype(jnp.float32) + mm(act, p["down"]) * g2).astype(jnp.bfloat16)
    return x


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true", help="CPU smoke: interpreted kernel, 2 layers, one config")
    p.add_argument("--xla-only", action="store_true", help="XLA's GEMMs only (for an XLA_FLAGS variant)")
    p.add_argument("--step-only", action="store_true", help="only the flow step (no GEMM table)")
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--tag", default="")
    args = p.parse_args()
    on_gpu = jax.devices()[0].platform == "gpu"
    interpret = not on_gpu
    layers = 2 if args.quick else LAYERS
    ceil = common.ceilings() if on_gpu else common.ceilings(n=512, copy_gb=0.05)
    bw = ceil["copy_tb_s"]
    print(
        f"device {common.device_name()}  ceilings {ceil['matmul_bf16_tflops']:.0f} TFLOP/s, {bw:.2f} TB/s",
        flush=True,
    )
    x = jr.normal(jr.key(9), (ROWS, max(k for k, _ in SHAPES.values())), jnp.bfloat16)
    res = {"ceilings": ceil, "rows": ROWS, "layers": layers, "gemm": {}, "step": {}}
    timeit = functools.partial(common.timeit, iters=args.iters)

    def measure(fn, *a) -> float:  # µs per call: device time on a GPU, else wall (min)
        return device_us(fn, a) if on_gpu else timeit(fn, *a)["min_ms"] * 1e3

    best = {}
    for name, (k, n) in SHAPES.items() if not args.step_only else ():
        ws, xk = weights(k, n, layers), x[:, :k]
        floor_us = k * n * 2 / (bw * 1e12) * 1e6
        t = measure(gemm_chain(xla_mm), xk, ws)
        row = {"floor_us": floor_us, "xla_us": t / layers, "kernel": []}
        print(f"{name:8s} ({k}x{n}): floor {floor_us:.2f} us, XLA {row['xla_us']:.2f} us/GEMM", flush=True)
        if not args.xla_only:
            for cfg in (c for c in configs(args.quick) if fits(c, k, n)):
                try:
                    tk = measure(kernel_chain(cfg, interpret), xk, ws)
                except Exception as e:  # a config Triton cannot compile: record it, go on
                    row["kernel"].append({**cfg, "error": str(e).splitlines()[0][:200]})
                    continue
                row["kernel"].append({**cfg, "us": tk / layers})
            ok = [c for c in row["kernel"] if "us" in c]
            if ok:
                b = min(ok, key=lambda c: c["us"])
                best[name] = {kk: v for kk, v in b.items() if kk != "us"}
                print(f"         best kernel {b['us']:.2f} us/GEMM: {best[name]}", flush=True)
        res["gemm"][name] = row
        common.save(f"flow_kernels_{jax.devices()[0].platform}{args.tag}", res)
    # One flow step: 18 layers, XLA's GEMMs and (per shape) the best kernel config.
    params = layer_params(layers)
    mods = [
        (jr.normal(jr.key(200 + i), (1, 3 * WIDTH)) * 0.1, jr.normal(jr.key(300 + i), (1, 3 * WIDTH)) * 0.1)
        for i in range(layers)
    ]
    caches = [
        (
            jr.normal(
                jr.key(400 + i), (-(-(PREFIX + ROWS) // KEY_BLOCK) * KEY_BLOCK, 1, HEAD_DIM), jnp.bfloat16
            ),
        )
        * 2
        for i in range(layers)
    ]
    pos = jnp.arange(ROWS, dtype=jnp.float32)[:, None] * 0.01
    cos, sin = jnp.cos(pos + jnp.zeros((1, HEAD_DIM))), jnp.sin(pos + jnp.zeros((1, HEAD_DIM)))
    xs = jr.normal(jr.key(7), (ROWS, WIDTH), jnp.bfloat16)
    variants = {"xla": xla_mm}
    if best and not args.xla_only:
        shape_of = {tuple(SHAPES[n_]): n_ for n_ in SHAPES}

        def mixed(h, w):
            cfg = best.get(shape_of[tuple(w.shape)])
            return xla_mm(h, w) if cfg is None else kernel_mm(cfg, interpret)(h, w)

        variants["kernel"] = mixed
    variants = {k: (mm, attend) for k, mm in variants.items()}
    if (
        not args.xla_only and not args.step_only
    ):  # XLA's GEMMs with the split-KV attention (`pi05.nn.pallas_attention`)
        variants["pallas_attention"] = (xla_mm, functools.partial(flow_attention, interpret=interpret))
    outs = {}
    for vname, (mm, att) in variants.items():
        f = jax.jit(functools.partial(flow_step, mm, att=att))
        t0 = time.perf_counter()
        f = f.lower(xs, params, mods, caches, cos, sin).compile()
        c_s = time.perf_counter() - t0
        t = timeit(f, xs, params, mods, caches, cos, sin)
        dev = measure(f, xs, params, mods, caches, cos, sin) / 1e3
        outs[vname] = f(xs, params, mods, caches, cos, sin)
        res["step"][vname] = {
            "median_ms": t["median_ms"],
            "min_ms": t["min_ms"],
            "device_ms": dev,
            "compile_s": c_s,
        }
        print(
            f"flow step ({layers} layers), {vname}: device {dev:.3f} ms, "
            f"wall median {t['median_ms']:.3f} ms, min {t['min_ms']:.3f} ms",
            flush=True,
        )
    res["step"]["ref_max_abs"] = float(jnp.abs(outs["xla"].astype(jnp.float32)).max())
    for vname in outs:
        if vname == "xla":
            continue
        d = jnp.abs(outs[vname].astype(jnp.float32) - outs["xla"].astype(jnp.float32))
        res["step"]["max_abs_diff" if vname == "kernel" else f"max_abs_diff_{vname}"] = float(d.max())
    if "kernel" in outs:
        print(
            f"kernel vs XLA: max |diff| {res['step']['max_abs_diff']:.4f} "
            f"of max {res['step']['ref_max_abs']:.2f}"
        )
    w_bytes = sum(k * n * 2 for k, n in SHAPES.values()) * layers
    res["step"]["weight_read_floor_ms"] = w_bytes / (bw * 1e12) * 1e3
    print("saved", common.save(f"flow_kernels_{jax.devices()[0].platform}{args.tag}", res))


if __name__ == "__main__":
    main()
