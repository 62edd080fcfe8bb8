"""Where a flow step's layer time goes: each `pi05.nn.flow_layer` kernel alone, and the model's own step.

    python benchmarks/flow_parts.py                 # on the GPU: kernel variants, then the model's step
    python benchmarks/flow_parts.py --quick         # CPU smoke run (interpreted, 2 layers, one variant each)

Part 1 times each of the five-kernel layer's kernels over 18 layers' weights (distinct buffers, as the
layers are) under a few tilings and input dtypes, device time per layer from a trace, against XLA's
op for the same job. Part 2 builds the full-size π0.5 (random bf16 weights, unstacked) and times one
flow step of `sample_actions` (XLA's path) by kernel, with each fusion's called computation from the
optimised HLO, so each kernel of the step can be named.
Writes benchmarks/results/flow_parts_<platform><tag>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import jax.random as jr

from pi05.nn import flow_layer
from pi05.nn.attention import attend

try:
    from benchmarks import common
    from benchmarks import flow_kernels as fk
except ImportError:  # run as a script
    import common  # type: ignore[no-redef]
    import flow_kernels as fk  # type: ignore[no-redef]

WIDTH, MLP, HEADS, HD, TP, SLOTS = 1024, 4096, 8, 256, 64, 1024


def _chain(fn):
    return jax.jit(lambda xs, ws: [fn(x, w) for x, w in zip(xs, ws, strict=True)])


def parts(layers: int, interpret: bool, measure, quick: bool) -> dict:
    """µs per layer of each kernel variant (a list of (name, fn, args) timed as one 18-layer chain)."""
    k = jr.split(jr.key(0), 8)
    x32 = [jr.normal(jr.fold_in(k[0], i), (1, TP, WIDTH)) for i in range(layers)]
    x16 = [a.astype(jnp.bfloat16) for a in x32]
    mod = jr.normal(k[1], (1, 3, WIDTH)) * 0.1
    wq = [
        jr.normal(jr.fold_in(k[2], i), (WIDTH, (HEADS + 2) * HD), jnp.bfloat16) * 0.03 for i in range(layers)
    ]
    wg = [jr.normal(jr.fold_in(k[3], i), (WIDTH, 2 * MLP), jnp.bfloat16) * 0.03 for i in range(layers)]
    wd = [jr.normal(jr.fold_in(k[4], i), (MLP, WIDTH), jnp.bfloat16) * 0.02 for i in range(layers)]
    h = jr.normal(k[5], (1, TP, MLP), jnp.bfloat16)
    pos = jnp.arange(TP, dtype=jnp.int32)[None, :] + 968
    cos, sin = flow_layer.rope_tables(pos, HD)
    qkv = [jr.normal(jr.fold_in(k[6], i), (1, HEADS + 2, TP, HD), jnp.bfloat16) for i in range(layers)]
    cache = [jr.normal(jr.fold_in(k[7], i), (1, SLOTS, 1, HD), jnp.bfloat16) for i in range(layers)]
    mp = jnp.broadcast_to(jnp.arange(SLOTS) < 968, (1, TP, SLOTS)).astype(jnp.int8)
    ms = jnp.broadcast_to(jnp.arange(TP) < 50, (1, TP, TP)).astype(jnp.int8)
    kw = dict(interpret=interpret)

    def rope(bn, bk, one_pass=False):
        return lambda x, w: flow_layer.norm_pair_matmul(
            x, mod, w, "rope", groups=HEADS + 2, q_heads=HEADS, rope_heads=HEADS + 1, cos=cos, sin=sin,
            block_n=bn, block_k=bk, one_pass=one_pass, **kw,
        )  # fmt: skip

    def geglu(bn, bk, one_pass=False):
        return lambda x, w: flow_layer.norm_pair_matmul(
            x, mod, w, "geglu", block_n=bn, block_k=bk, one_pass=one_pass, **kw
        )

    def resid(bn, bk, split):
        return lambda x, w: flow_layer.matmul_residual(
            x, h, w, mod, block_n=bn, block_k=bk, split=split, **kw
        )

    def att(bt, bkk, ct, ch):
        return lambda q, c: flow_layer.flow_attend(
            q, c, c, mp, ms, q_heads=HEADS, block_t=bt, block_k=bkk, combine_t=ct, combine_h=ch, **kw
        )

    def xla_att(q, c):
        qq = q[:, :HEADS].transpose(0, 2, 1, 3)  # [b, tp, n, h]
        kk = jnp.concatenate([c, q[:, HEADS : HEADS + 1].transpose(0, 2, 1, 3)], axis=1)
        vv = jnp.concatenate([c, q[:, HEADS + 1 :].transpose(0, 2, 1, 3)], axis=1)
        mask = jnp.concatenate([mp, ms], axis=-1) != 0
        return attend(qq, kk, vv, mask)

    def xla_norm_mm(x, w):
        xf = x.astype(jnp.float32)
        y = (
            xf * jax.lax.rsqrt(jnp.mean(xf * xf, axis=-1, keepdims=True) + 1e-6) * (1 + mod[:, 0:1])
            + mod[:, 1:2]
        )
        return jnp.einsum("btd,de->bte", y.astype(jnp.bfloat16), w)

    variants = [
        ("qkv", "xla norm+GEMM", xla_norm_mm, x16, wq),
        ("qkv", "f32 x, two-pass, bn16 bk128", rope(16, 128), x32, wq),
        ("qkv", "bf16 x, two-pass, bn16 bk128", rope(16, 128), x16, wq),
        ("qkv", "f32 x, one-pass, bn16 bk128", rope(16, 128, True), x32, wq),
        ("qkv", "f32 x, two-pass, bn32 bk64", rope(32, 64), x32, wq),
        ("qkv", "bf16 x, two-pass, bn64 bk128", rope(64, 128), x16, wq),
        ("gate_up", "xla norm+GEMM", xla_norm_mm, x16, wg),
        ("gate_up", "f32 x, two-pass, bn32 bk128", geglu(32, 128), x32, wg),
        ("gate_up", "bf16 x, two-pass, bn32 bk128", geglu(32, 128), x16, wg),
        ("gate_up", "bf16 x, two-pass, bn64 bk64", geglu(64, 64), x16, wg),
        ("down", "split 2, bn32", resid(32, 128, 2), x32, wd),
        ("down", "split 4, bn32", resid(32, 128, 4), x32, wd),
        ("down", "split 8, bn64", resid(64, 128, 8), x32, wd),
        ("attention", "xla attend", xla_att, qkv, cache),
        ("attention", "64 rows, 64 keys", att(64, 64, 16, 64), qkv, cache),
        ("attention", "64 rows, 128 keys", att(64, 128, 16, 64), qkv, cache),
        ("attention", "64 rows, 256 keys", att(64, 256, 16, 64), qkv, cache),
        ("attention", "16 rows, 128 keys", att(16, 128, 16, 64), qkv, cache),
        ("attention", "64 rows, 128 keys, merge 64x32", att(64, 128, 64, 32), qkv, cache),
    ]
    if quick:
        seen, keep = set(), []
        for v in variants:
            if v[0] not in seen and v[1].startswith(("f32", "split", "64 rows")):
                seen.add(v[0])
                keep.append(v)
        variants = keep
    out: dict = {}
    for part, name, fn, a, b in variants:
        f = _chain(fn)
        try:
            by = measure(f, a, b)
        except Exception as e:  # a tiling Triton cannot compile: record it, go on
            out.setdefault(part, {})[name] = {"error": str(e).splitlines()[0][:300]}
            print(f"{part:9s} {name:36s} failed: {out[part][name]['error']}", flush=True)
            continue
        total = sum(by.values()) / layers
        out.setdefault(part, {})[name] = {
            "us_per_layer": total,
            "by_kernel_us": {n: v / layers for n, v in by.items()},
        }
        print(f"{part:9s} {name:36s} {total:7.2f} us/layer  {list(by)[:3]}", flush=True)
    return out


def _ops_of(hlo: str, kernel: str) -> str:
    """The opcodes of the fused computation behind a kernel name (HLO names use '.' where kernels use '_')."""
    pat = re.escape(kernel).replace("_", "[_.]")
    m = re.search(rf"\n\s*(?:ROOT )?%?{pat} = [^\n]*?calls=%?([\w.\-]+)", hlo)
    if not m:
        return ""
    body = re.search(rf"\n%?{re.escape(m.group(1))} [^\n]*\{{\n(.*?)\n\}}", hlo, re.S)
    if not body:
        return m.group(1)
    ops = re.findall(r"= \S+ ([a-z\-]+)\(", body.group(1))
    return m.group(1) + ": " + ",".join(dict.fromkeys(o for o in ops if o not in ("parameter", "constant")))


def model_step(iters: int, config: str = "pi05") -> dict:
    """One flow step of the full-size π0.5's `sample_actions` (XLA), device time by kernel and the HLO."""
    import pi05
    from pi05.vla import flow_field, flow_modulations, prefill

    try:
        from benchmarks import inference as binf
    except ImportError:
        import inference as binf  # type: ignore[no-redef]
    from recipes import zoo

    cfg = dataclasses.replace(zoo.config(config), dtype="bfloat16", unroll=True)
    model = pi05.unstack_layers(binf.random_model(cfg, jnp.bfloat16))
    obs = binf.observation(cfg, 1, 200)
    prefix, _, cache = jax.jit(prefill)(model, obs)
    velocity, buf = flow_field(model, obs, cache, prefix.expert_mask, prefix.expert_start)
    mods = jax.tree.map(lambda a: a[0], flow_modulations(model, 1, 10))
    x = jr.normal(jr.key(3), (1, cfg.action_horizon, cfg.action_dim))
    step = jax.jit(lambda x, m, b: velocity(x, jnp.float32(1.0), m, b)[0])
    compiled = step.lower(x, mods, buf).compile()
    hlo = compiled.as_text()
    if os.environ.get("OUT"):  # the device call's folder that comes back: the HLO, to read offline
        Path(os.environ["OUT"], "flow_step_hlo.txt").write_text(hlo)
    by = fk.device_by_kernel(compiled, (x, mods, buf))
    kinds = {name: _ops_of(hlo, name) for name in by}
    t = common.timeit(compiled, x, mods, buf, iters=iters)
    print(
        f"model flow step: wall median {t['median_ms']:.3f} ms, device {sum(by.values()) / 1e3:.3f} ms",
        flush=True,
    )
    for n, us in list(by.items())[:25]:
        print(f"  {us:8.1f} us  {n}  ({kinds[n]})", flush=True)
    return {
        "wall": t,
        "device_us": sum(by.values()),
        "by_kernel_us": by,
        "called": kinds,
        "hlo_chars": len(hlo),
    }


def main():
    p = argparse.ArgumentParser()
    p.add_argument(
        "--quick", action="store_true", help="CPU smoke: interpreted, 2 layers, a variant per part"
    )
    p.add_argument("--skip-model", action="store_true", help="only the kernel variants")
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--tag", default="")
    args = p.parse_args()
    on_gpu = jax.devices()[0].platform == "gpu"
    layers = 2 if args.quick else 18

    def measure(fn, *a) -> dict:
        if on_gpu:
            return fk.device_by_kernel(fn, a)
        return {"wall": common.timeit(fn, *a, iters=2, warmup=1)["min_ms"] * 1e3}

    res = {"layers": layers, "parts": parts(layers, not on_gpu, measure, args.quick)}
    name = f"flow_parts_{jax.devices()[0].platform}{args.tag}"
    common.save(name, res)
    if on_gpu and not args.skip_model:
        res["model_step"] = model_step(args.iters)
    print("saved", common.save(name, res))


if __name__ == "__main__":
    main()
