"""Where a flow step's layer time goes: the attention's kernels alone, and the model's own flow step.

    python benchmarks/flow_parts.py                 # on the GPU: attention variants, then the model's step
    python benchmarks/flow_parts.py --quick         # CPU smoke run (interpreted, 2 layers, one variant)

Part 1 times a flow step's attention (50 queries x 8 heads over one key head's 1 018 keys) over 18
layers' caches (distinct buffers, as the layers are), device time per layer by kernel from a trace:
XLA's `attend` against the split-KV `pi05.nn.pallas_attention.flow_attention` in a few tilings. Part 2
builds the full-size π0.5 (random bf16 weights, unstacked) and times one flow step of `sample_actions`
by kernel, for each `--attn`, with each fusion's called computation from the optimised HLO (so every
kernel of the step can be named) and the HLO itself in $OUT when set.
Writes benchmarks/results/flow_parts_<platform><tag>.json.

Session 25 (H200, `flow_parts_gpu_s25c.json`) also timed a five-kernel Pallas expert layer (norm-fused
QKV with RoPE, this attention, split-K O and down projections with atomic residual adds, norm-fused
gate/up with GeGLU): every GEMM kernel was 2-3x slower than XLA's fusions, so it was removed (git
history: `pi05/nn/flow_layer.py` at 47d8c0d).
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

from pi05.nn.attention import attend
from pi05.nn.pallas_attention import KEY_BLOCK, flow_attention

try:
    from benchmarks import common
    from benchmarks import flow_kernels as fk
except ImportError:  # run as a script
    import common  # type: ignore[no-redef]
    import flow_kernels as fk  # type: ignore[no-redef]

HEADS, HD, ROWS, PREFIX = 8, 256, 50, 968


def attention(layers: int, interpret: bool, measure, quick: bool) -> dict:
    """µs per layer of each attention variant, timed as one 18-layer chain, by kernel."""
    s = -(-(PREFIX + ROWS) // KEY_BLOCK) * KEY_BLOCK
    q = jr.normal(jr.key(1), (1, ROWS, HEADS, HD), jnp.bfloat16) * HD**-0.5
    kv = [jr.normal(jr.key(10 + i), (1, s, 1, HD), jnp.bfloat16) for i in range(layers)]
    mask = jnp.broadcast_to(jnp.arange(s) < PREFIX + ROWS, (1, ROWS, s))

    def split(**kw):
        return lambda q, c: flow_attention(q, c, c, mask, interpret=interpret, **kw)

    variants = [
        ("xla attend", lambda q, c: attend(q, c, c, mask)),
        ("64 rows, 128 keys", split()),
        ("64 rows, 128 keys, 8 warps", split(num_warps=8)),
        ("64 rows, 128 keys, merge 64x32", split(merge_t=64, merge_h=32)),
        ("64 rows, 128 keys, merge 16x128", split(merge_h=128)),
        ("64 rows, 128 keys, XLA's merge", split(merge="xla")),
        ("64 rows, 64 keys", split(block_k=64)),
        ("32 rows, 128 keys", split(block_t=32)),
    ]
    if quick:
        variants = variants[:2]
    want = jax.jit(variants[0][1])(q, kv[0]).astype(jnp.float32)
    out: dict = {}
    for name, fn in variants:
        f = jax.jit(lambda q, kv, fn=fn: [fn(q, c) for c in kv])
        try:
            by = measure(f, q, kv)
            err = float(jnp.abs(f(q, kv)[0].astype(jnp.float32) - want).max())
        except Exception as e:  # a tiling Triton cannot compile: record it, go on
            out[name] = {"error": str(e).splitlines()[0][:300]}
            print(f"attention {name:34s} failed: {out[name]['error']}", flush=True)
            continue
        total = sum(by.values()) / layers
        out[name] = {
            "us_per_layer": total,
            "max_abs_diff": err,
            "by_kernel_us": {n: v / layers for n, v in by.items()},
        }
        print(
            f"attention {name:34s} {total:7.2f} us/layer (max |diff| {err:.4f})  {list(by)[:3]}", flush=True
        )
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


def build(config: str = "pi05"):
    """The full-size model (random bf16 weights, unstacked, unrolled) and its benchmark observation."""
    import pi05

    try:
        from benchmarks import inference as binf
    except ImportError:
        import inference as binf  # type: ignore[no-redef]
    from recipes import zoo

    cfg = dataclasses.replace(zoo.config(config), dtype="bfloat16", unroll=True)
    return pi05.unstack_layers(binf.random_model(cfg, jnp.bfloat16)), binf.observation(cfg, 1, 200)


def model_step(iters: int, model, obs, attn: str = "xla") -> dict:
    """One flow step of `model`'s `sample_actions` under `attn`, device time by kernel and the HLO."""
    import pi05
    from pi05.vla import flow_field, flow_modulations, prefill

    model = pi05.with_config(model, attn_impl=attn)
    cfg = model.config
    # The prefix's cache by shape only, filled at random (compiling the prefill would double the call).
    cache = jax.eval_shape(lambda m, o: prefill(m, o)[2], model, obs)
    cache = jax.tree.map(lambda a: jr.normal(jr.key(4), a.shape, a.dtype), cache)
    visible = jnp.ones((1, cache.capacity), bool)
    start = jnp.full((1,), cache.capacity, jnp.int32)
    _, buf = flow_field(model, obs, cache, visible, start)
    mods = jax.tree.map(lambda a: a[0], flow_modulations(model, 1, 10))
    x = jr.normal(jr.key(3), (1, cfg.action_horizon, cfg.action_dim))

    def one_step(model, obs, cache, x, mods, buf):  # the weights are arguments, as in `sample_actions`
        velocity, _ = flow_field(model, obs, cache, visible, start)
        return velocity(x, jnp.float32(1.0), mods, buf)[0]

    args = (model, obs, cache, x, mods, buf)
    compiled = jax.jit(one_step).lower(*args).compile()
    hlo = compiled.as_text()
    if os.environ.get("OUT"):  # the device call's folder that comes back: the HLO, to read offline
        Path(os.environ["OUT"], f"flow_step_hlo_{attn}.txt").write_text(hlo)
    by = fk.device_by_kernel(compiled, args)
    kinds = {name: _ops_of(hlo, name) for name in by}
    t = common.timeit(compiled, *args, iters=iters)
    print(
        f"model flow step ({attn}): wall median {t['median_ms']:.3f} ms, "
        f"device {sum(by.values()) / 1e3:.3f} ms",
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
    p.add_argument("--quick", action="store_true", help="CPU smoke: interpreted, 2 layers, one variant")
    p.add_argument("--attns", default="xla,pallas", help="the model step's attention implementations")
    p.add_argument("--skip-model", action="store_true", help="only the attention variants")
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--tag", default="")
    args = p.parse_args()
    on_gpu = jax.devices()[0].platform == "gpu"
    layers = 2 if args.quick else 18

    def measure(fn, *a) -> dict:
        if on_gpu:
            return fk.device_by_kernel(fn, a)
        return {"wall": common.timeit(fn, *a, iters=2, warmup=1)["min_ms"] * 1e3}

    res = {"layers": layers, "attention": attention(layers, not on_gpu, measure, args.quick)}
    name = f"flow_parts_{jax.devices()[0].platform}{args.tag}"
    common.save(name, res)
    if on_gpu and not args.skip_model:
        model, obs = build()
        res["model_step"] = {}
        for a in args.attns.split(","):
            res["model_step"][a] = model_step(args.iters, model, obs, a)
            common.save(name, res)
    print("saved", common.save(name, res))


if __name__ == "__main__":
    main()
