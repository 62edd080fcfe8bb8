"""Full-size π0.5 inference latency: `sample_actions` (batch 1 and 8) and hierarchical `infer`.

    python benchmarks/inference.py                 # full size, on the GPU (random bf16 weights)
    python benchmarks/inference.py --config pi05-dummy --image-size 224   # CPU smoke / regression run
    python benchmarks/inference.py --unroll        # unrolled and unstacked (--stacked: the old layout)
    python benchmarks/inference.py --unstack       # unstacked layers, flow steps in a loop (fast compile)

Three 224 px cameras, 200 prompt tokens (all valid), a 50-step chunk, 10 flow steps, a 12-token subtask.
Prints a table with the floor computed from this run's measured ceilings: prefix FLOPs (XLA's count)
at the measured bf16 matmul rate + the bytes each flow step must read (expert weights + prefix KV cache)
at the measured copy bandwidth. Writes benchmarks/results/inference_<device>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr

import pi05
from pi05.staged import StagedInfer, StagedSampler
from pi05.vla import prefill
from recipes import zoo

try:
    from benchmarks import common
except ImportError:  # run as a script
    import common  # type: ignore[no-redef]


def random_model(cfg, dtype):
    @eqx.filter_jit
    def make(key):
        m = zoo.build(cfg, key=key)
        return jax.tree.map(lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, m)

    return make(jr.key(0))


def observation(cfg, batch, n_tokens):
    s = cfg.vision.image_size
    k = jr.split(jr.key(1), 3)
    images = {
        c: jr.uniform(jr.fold_in(k[0], i), (batch, s, s, 3), minval=-1, maxval=1)
        for i, c in enumerate(cfg.cameras)
    }
    tokens = jr.randint(k[1], (batch, cfg.max_token_len), 1, min(cfg.vocab_size, 1000))
    mask = jnp.arange(cfg.max_token_len)[None, :] < n_tokens
    return pi05.Observation.make(
        images,
        jr.normal(k[2], (batch, cfg.state_dim)),
        tokens,
        token_mask=jnp.broadcast_to(mask, tokens.shape),
    )


def stream_arrays(model, i: int) -> list:
    """Stream i's layer weights, stacked or unstacked (`pi05.unstack_layers`)."""
    blocks = model.llm.blocks if isinstance(model.llm.blocks, tuple) else (model.llm.blocks,)
    return [b.streams[i] for b in blocks]


def prefix_flop_count(cfg, b, n_prompt) -> float:
    """Matmul FLOPs of the prefix pass (SigLIP over every camera + the backbone over the prefix).

    Counted analytically: XLA's cost analysis counts a scanned layer once, not once per layer.
    """
    v, g = cfg.vision, cfg.backbone
    n_img = v.num_patches
    w = v.width
    vit_layer = n_img * (4 * w * w + 2 * w * v.mlp_dim) + 2 * n_img * n_img * w  # qkvo + mlp + attention
    vit = len(cfg.cameras) * (n_img * v.patch_size**2 * 3 * w + v.depth * vit_layer + n_img * w * g.width)
    t = len(cfg.cameras) * n_img + n_prompt
    d, h = g.width, g.head_dim
    proj = d * h * (2 * g.num_heads + 2 * g.num_kv_heads) + 3 * d * g.mlp_dim
    llm = g.depth * (t * proj + 2 * t * t * g.num_heads * h)
    return 2.0 * b * (vit + llm)


def counts(arg: str) -> list[int]:
    """`--staged 2,5` -> [2, 5]."""
    return [int(x) for x in arg.split(",") if x]


def time_staged(stages, call, want, obs, noise, iters: int) -> dict:
    """Times `call(obs, noise)` of a `pi05.staged` sampler; its largest difference from `want`, the
    one-program result for the same inputs."""
    t = common.timeit(call, obs, noise, iters=iters)
    diff = float(jnp.max(jnp.abs(call(obs, noise) - want)))
    total = sum(stages.compile_s.values())
    row = f"median {t['median_ms']:.2f} ms  min {t['min_ms']:.2f} ms  "
    row += f"(compile {total:.1f} s; max |diff| {diff:.2g})"
    return {**t, "compile_s": stages.compile_s, "max_abs_diff": diff, "row": row}


def time_drafts(model, obs, noise, drafts: dict, kw: dict, want, iters: int, rows: list) -> dict:
    """Times `infer` with each draft of the subtask (greedy speculative decoding); per draft: the
    backbone passes the decoding took, whether the subtask is the plain one, the actions' largest
    difference from `want` (plain `infer`)."""
    drafted = jax.jit(lambda m, o, n, d: pi05.infer(m, o, noise=n, draft=d, **kw))
    passes = jax.jit(
        lambda m, o, d: pi05.generate(m, o, max_new_tokens=kw["max_subtask_tokens"], draft=d).passes
    )
    t0 = time.perf_counter()
    compiled = drafted.lower(model, obs, noise, next(iter(drafts.values()))).compile()
    out = {"infer_draft_compile_s": time.perf_counter() - t0}
    for label, d in drafts.items():
        got = compiled(model, obs, noise, d)
        e = common.timeit(lambda o, n, d=d: compiled(model, o, n, d).actions, obs, noise, iters=iters)
        e["passes"] = int(passes(model, obs, d))
        e["same_subtask"] = bool(jnp.all(got.subtask == drafts["right"])) if "right" in drafts else None
        e["max_abs_diff"] = float(jnp.max(jnp.abs(got.actions - want)))
        out[f"infer_draft_{label}"] = e
        rows.append(
            (
                f"infer b=1, {label} draft",
                f"median {e['median_ms']:.2f} ms  min {e['min_ms']:.2f} ms  ({e['passes']} backbone passes "
                f"for {kw['max_subtask_tokens']} tokens; same subtask {e['same_subtask']}; "
                f"max |diff| {e['max_abs_diff']:.2g})",
            )
        )
        print(rows[-1], flush=True)
    return out


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--config", default="pi05")
    p.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float32"])
    p.add_argument("--attn", default="xla", choices=["xla", "cudnn", "pallas"])
    p.add_argument("--batches", default="1,8")
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--image-size", type=int, default=None)
    p.add_argument("--subtask-tokens", type=int, default=12)
    p.add_argument("--tag", default="")
    p.add_argument(
        "--conv-stem",
        action="store_true",
        help="SigLIP's patch embedding as the convolution (before session 24)",
    )
    p.add_argument(
        "--flow-slots",
        type=int,
        default=None,
        help="round the flow steps' key buffers up to a multiple of this (pi05.vla.FLOW_SLOTS_MULTIPLE)",
    )
    p.add_argument("--unroll", action="store_true", help="unroll layers and flow steps (no loop overhead)")
    p.add_argument("--stacked", action="store_true", help="with --unroll: keep the stacked layer layout")
    p.add_argument(
        "--unstack",
        action="store_true",
        help="unstacked layers without --unroll: layers still run straight-line, the flow steps in a loop "
        "(a fraction of the unrolled compile time)",
    )
    p.add_argument(
        "--staged",
        default="",
        help="comma-separated flow-segment counts: also time `pi05.staged.StagedSampler` with each "
        "(the stages' host dispatch overlapping the device), against the one-program sampler",
    )
    p.add_argument(
        "--staged-infer",
        default="",
        help="comma-separated flow-segment counts: also time `pi05.staged.StagedInfer` with each, "
        "against `infer`",
    )
    p.add_argument(
        "--draft",
        action="store_true",
        help="also time `infer` with a draft of the subtask (greedy speculative decoding): the right one "
        "(the previous call's subtask, a control loop's steady state) and a wrong one (zeros); with "
        "--staged-infer, the drafted `StagedInfer` too",
    )
    p.add_argument("--skip-infer", action="store_true", help="no hierarchical `infer` (saves its compile)")
    args = p.parse_args()

    if args.conv_stem:
        common.use_conv_stem()
    if args.flow_slots:
        pi05.vla.FLOW_SLOTS_MULTIPLE = args.flow_slots
    cfg = zoo.config(args.config)
    cfg = dataclasses.replace(cfg, dtype=args.dtype, attn_impl=args.attn, unroll=args.unroll)
    if args.image_size:
        cfg = dataclasses.replace(cfg, vision=dataclasses.replace(cfg.vision, image_size=args.image_size))
    if cfg.max_token_len < 200 + args.subtask_tokens and args.config == "pi05":
        cfg = dataclasses.replace(cfg, max_token_len=200)
    dtype = jnp.bfloat16 if args.dtype == "bfloat16" else jnp.float32
    unstack = (args.unroll and not args.stacked) or args.unstack
    print(
        f"device {common.device_name()}  config {cfg.name}  dtype {args.dtype}  "
        f"attn {args.attn}  unroll {args.unroll}  layers {'unstacked' if unstack else 'stacked'}",
        flush=True,
    )
    ceil = common.ceilings() if jax.devices()[0].platform == "gpu" else common.ceilings(n=1024, copy_gb=0.25)
    print(
        f"ceilings: {ceil['matmul_bf16_tflops']:.0f} TFLOP/s bf16 matmul, {ceil['copy_tb_s']:.2f} TB/s copy",
        flush=True,
    )
    t0 = time.perf_counter()
    model = random_model(cfg, dtype)
    if unstack:  # once, eagerly: each layer's weights in their own buffers (no per-call slice copies)
        model = pi05.unstack_layers(model)
    common.sync(jax.tree.leaves(model))
    print(f"built model in {time.perf_counter() - t0:.1f} s", flush=True)
    n_prompt = min(200, cfg.max_token_len)

    sample = jax.jit(lambda m, o, n: pi05.sample_actions(m, o, noise=n, num_steps=10))
    kw = dict(max_subtask_tokens=args.subtask_tokens, eos_id=-1, num_steps=10)

    def infer_fn(m, o, n):  # the actions and the decoded subtask (the right draft for `--draft`)
        out = pi05.infer(m, o, noise=n, **kw)
        return out.actions, out.subtask

    infer = jax.jit(infer_fn)
    pre = jax.jit(lambda m, o: prefill(m, o)[2])
    rows, results = (
        [],
        {
            "config": cfg.name,
            "dtype": args.dtype,
            "attn": args.attn,
            "flow_slots": args.flow_slots,
            "ceilings": ceil,
        },
    )
    results["layers"] = "unstacked" if unstack else "stacked"
    name = f"inference_{jax.devices()[0].platform}{args.tag}"
    results["unroll"] = args.unroll
    for b in [int(x) for x in args.batches.split(",")]:
        obs = observation(cfg, b, n_prompt)
        noise = jr.normal(jr.key(2), (b, cfg.action_horizon, cfg.action_dim), jnp.float32)
        t0 = time.perf_counter()
        compiled = sample.lower(model, obs, noise).compile()
        compile_s = time.perf_counter() - t0
        ts = common.timeit(compiled, model, obs, noise, iters=args.iters)
        for k in counts(args.staged):
            st = StagedSampler(model, obs, num_steps=10, flow_segments=k)
            want = compiled(model, obs, noise)
            entry = time_staged(st, lambda o, n, st=st: st(o, noise=n), want, obs, noise, args.iters)
            results.setdefault(f"batch_{b}_staged", {})[str(k)] = entry
            rows.append((f"staged b={b}, {k} flow spans", entry["row"]))
            print(rows[-1], flush=True)
            common.save(name, results)  # what ran so far survives a device call's time limit
        pre_c = pre.lower(model, obs).compile()
        tp = common.timeit(pre_c, model, obs, iters=args.iters)
        prefix_flops = prefix_flop_count(cfg, b, n_prompt)
        expert_bytes = sum(
            x.size * x.dtype.itemsize
            for x in jax.tree.leaves(
                eqx.filter((stream_arrays(model, 1), model.llm.final_norms[1], model.head), eqx.is_array)
            )
        )
        kv = jax.eval_shape(lambda m, o: prefill(m, o)[2], model, obs)
        kv_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves((kv.k, kv.v)))  # any layout
        floor_ms = (
            prefix_flops / (ceil["matmul_bf16_tflops"] * 1e12) * 1e3
            + 10 * (expert_bytes + kv_bytes) / (ceil["copy_tb_s"] * 1e12) * 1e3
        )
        r = {
            "sample_actions": ts,
            "prefix_only": tp,
            "compile_s": compile_s,
            "prefix_tflop": prefix_flops / 1e12,
            "expert_gb": expert_bytes / 1e9,
            "kv_gb": kv_bytes / 1e9,
            "floor_ms": floor_ms,
            "vs_floor": ts["median_ms"] / floor_ms if floor_ms else None,
        }
        results[f"batch_{b}"] = r  # filled in below; saved after each measurement
        common.save(name, results)
        rows += [
            (
                f"sample_actions b={b}",
                f"median {ts['median_ms']:.2f} ms  min {ts['min_ms']:.2f} ms  (compile {compile_s:.1f} s)",
            ),
            (f"  prefix only b={b}", f"median {tp['median_ms']:.2f} ms  ({prefix_flops / 1e12:.2f} TFLOP)"),
            (f"  floor b={b}", f"{floor_ms:.2f} ms  -> {r['vs_floor']:.2f}x of floor"),
        ]
        if b == 1 and not args.skip_infer:
            t0 = time.perf_counter()
            inf_c = infer.lower(model, obs, noise).compile()
            ti = common.timeit(inf_c, model, obs, noise, iters=args.iters)
            r["infer"] = ti
            r["infer_compile_s"] = time.perf_counter() - t0
            common.save(name, results)
            want, subtask = inf_c(model, obs, noise)
            drafts = {"right": subtask, "wrong": jnp.zeros_like(subtask)} if args.draft else {}
            if drafts:
                r.update(time_drafts(model, obs, noise, drafts, kw, want, args.iters, rows))
                common.save(name, results)
            for k in counts(args.staged_infer):
                st = StagedInfer(model, obs, flow_segments=k, **kw)
                entry = time_staged(
                    st, lambda o, n, st=st: st(o, noise=n).actions, want, obs, noise, args.iters
                )
                results.setdefault("batch_1_staged_infer", {})[str(k)] = entry
                rows.append((f"staged infer b=1, {k} flow spans", entry["row"]))
                print(rows[-1], flush=True)
                common.save(name, results)
                if drafts:
                    st = StagedInfer(model, obs, flow_segments=k, drafted=True, **kw)
                    call = lambda o, n, st=st, d=subtask: st(o, noise=n, draft=d).actions
                    entry = time_staged(st, call, want, obs, noise, args.iters)
                    results.setdefault("batch_1_staged_infer_right_draft", {})[str(k)] = entry
                    rows.append((f"staged infer b=1, {k} flow spans, right draft", entry["row"]))
                    print(rows[-1], flush=True)
                    common.save(name, results)
            # Each decoded token reads the whole backbone stream, the tied embedding (logits) and the cache.
            backbone_bytes = sum(
                x.size * x.dtype.itemsize
                for x in jax.tree.leaves(
                    eqx.filter((stream_arrays(model, 0), model.llm.embedder), eqx.is_array)
                )
            )
            decode_ms = (backbone_bytes + kv_bytes) / (ceil["copy_tb_s"] * 1e12) * 1e3
            r["decode_gb_per_token"] = (backbone_bytes + kv_bytes) / 1e9
            r["infer_floor_ms"] = floor_ms + args.subtask_tokens * decode_ms
            r["infer_floor_one_pass_ms"] = floor_ms + decode_ms  # a right draft: the tokens in one pass
            rows.append(
                (
                    f"infer ({args.subtask_tokens}-token subtask) b=1",
                    f"median {ti['median_ms']:.2f} ms  min {ti['min_ms']:.2f} ms  "
                    f"(floor {r['infer_floor_ms']:.2f} ms: + {decode_ms:.2f} ms per token; "
                    f"{r['infer_floor_one_pass_ms']:.2f} ms for one pass)",
                )
            )
        print(common.table(rows[-4:] if b == 1 else rows[-3:]), flush=True)
    results["peak_memory_gb"] = common.peak_memory_gb()
    print("\n" + common.table(rows))
    print("saved", common.save(name, results))


if __name__ == "__main__":
    main()
