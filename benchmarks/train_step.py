"""Full-size π0.5 training step: time, samples/s, MFU and peak memory, full fine-tuning or LoRA.

    python benchmarks/train_step.py                       # full fine-tuning, batch 32, bf16 compute
    python benchmarks/train_step.py --lora                # LoRA (rank 16 on both streams), frozen base
    python benchmarks/train_step.py --config pi05-dummy --batch 2 --image-size 28   # CPU smoke run

Random weights and a random batch (three 224 px cameras, 200 prompt tokens of which the last 60 are FAST
targets, a 50-step action chunk). Model FLOPs are XLA's count of one forward loss evaluation × 3
(forward + backward, no remat recompute counted), so MFU = model FLOP/s ÷ the bf16 matmul ceiling
measured in the same run. Run each mode in its own process: peak memory is per process.
Writes benchmarks/results/train_step_<mode>_<device>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

from pi05.train import losses
from pi05.train.lora import LoRARule
from pi05.train.optim import OptimConfig
from pi05.train.step import TrainConfig, Trainer
from recipes import zoo

try:
    from benchmarks import common
except ImportError:
    import common  # type: ignore[no-redef]


def batch(cfg, b, n_fast=60):
    rng = np.random.default_rng(0)
    s, length = cfg.vision.image_size, cfg.max_token_len
    pos = np.arange(length)[None, :]
    target = (pos >= length - n_fast) & np.ones((b, 1), bool)
    return {
        "images": {c: rng.uniform(-1, 1, (b, s, s, 3)).astype(np.float32) for c in cfg.cameras},
        "image_masks": {c: np.ones((b,), bool) for c in cfg.cameras},
        "state": rng.normal(size=(b, cfg.state_dim)).astype(np.float32),
        "tokens": rng.integers(1, 1000, (b, length)).astype(np.int32),
        "token_mask": np.ones((b, length), bool),
        "token_ar_mask": target,
        "token_loss_mask": target,
        "token_expert_mask": ~target,
        "actions": rng.normal(size=(b, cfg.action_horizon, cfg.action_dim)).astype(np.float32),
        "flow_mask": np.ones((b,), bool),
    }


def forward_flops(cfg) -> float:
    """Matmul FLOPs of one example's forward loss (counted analytically: XLA counts a scan body once)."""
    from inference import prefix_flop_count

    length = cfg.max_token_len
    flops = prefix_flop_count(cfg, 1, length)
    if cfg.expert is not None:
        e, g = cfg.expert, cfg.backbone
        t = cfg.action_horizon + (1 if cfg.head.suffix_len(0) else 0)
        s = len(cfg.cameras) * cfg.vision.num_patches + length + t
        proj = e.width * e.head_dim * (2 * e.num_heads + 2 * e.num_kv_heads) + 3 * e.width * e.mlp_dim
        flops += 2.0 * e.depth * (t * proj + 2 * t * s * e.num_heads * e.head_dim)
        del g
    return flops + 2.0 * (length - 1) * cfg.backbone.width * cfg.vocab_size  # logits of the CE


def add_args(p: argparse.ArgumentParser) -> None:
    """The options shared with benchmarks/train_memory.py (same names, same meaning)."""
    p.add_argument("--config", default="pi05")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--lora", action="store_true")
    p.add_argument("--remat", default="full", choices=["none", "full", "dots", "mlp"])
    p.add_argument("--image-size", type=int, default=None)
    p.add_argument("--no-ema", action="store_true")
    p.add_argument("--mu-bf16", action="store_true")
    p.add_argument("--nu-bf16", action="store_true", help="Adam's second moment stored in bf16")
    p.add_argument("--bf16-grads", action="store_true")
    p.add_argument(
        "--microbatches",
        type=int,
        default=1,
        help="gradient accumulation: the batch in this many parts in turn (TrainConfig.microbatches)",
    )
    p.add_argument("--attn", default="xla", choices=["xla", "cudnn"])
    p.add_argument(
        "--ce-chunk",
        type=int,
        default=None,
        help="rows per example per CE logits chunk (pi05.token_loss.CE_CHUNK)",
    )
    p.add_argument(
        "--ce-every-position",
        action="store_true",
        help="logits at every text position (session 16's loss; pi05.token_loss.CE_COMPACT off)",
    )
    p.add_argument(
        "--ce-autodiff-grad",
        action="store_true",
        help="the logits' backward by plain autodiff (float32 matmuls; before pi05.nn.layers.tied_logits)",
    )
    p.add_argument(
        "--profile",
        type=int,
        default=0,
        metavar="N",
        help="also trace N more steps: device time per step by kernel kind (benchmarks/profile.py's table)",
    )
    p.add_argument("--tag", default="")


LORA_RULES = (
    LoRARule(pattern=r"llm\.blocks\.streams\.0\.(q|kv|o|mlp\.gating|mlp\.linear)$", rank=16, alpha=16.0),
    LoRARule(pattern=r"llm\.blocks\.streams\.1\.(q|kv|o|mlp\.gating|mlp\.linear)$", rank=32, alpha=32.0),
)


def model_config(args):
    if args.ce_chunk:  # rows per example per chunk: smaller [B * chunk, V] float32 logits in the loss
        import pi05.token_loss

        pi05.token_loss.CE_CHUNK = args.ce_chunk
    if args.ce_every_position:  # the baseline of session 17's change
        import pi05.token_loss

        pi05.token_loss.CE_COMPACT = False
    if args.ce_autodiff_grad:  # the baseline of session 16's change: autodiff's float32 cotangent matmuls
        from pi05.nn import layers

        layers.Embedder.logits = lambda self, x: jnp.einsum(
            "...d,vd->...v", x, self.table.astype(x.dtype), preferred_element_type=jnp.float32
        )
    cfg = dataclasses.replace(
        zoo.config(args.config), remat=args.remat, dtype="bfloat16", attn_impl=args.attn
    )
    if args.image_size:
        cfg = dataclasses.replace(cfg, vision=dataclasses.replace(cfg.vision, image_size=args.image_size))
    return cfg


def prepare_model(model, args):
    """openpi-style LoRA: only the adapters train; the frozen base is stored in bfloat16."""
    if args.lora:
        model = jax.tree.map(lambda x: x.astype(jnp.bfloat16) if eqx.is_inexact_array(x) else x, model)
    return model


def train_config(args) -> TrainConfig:
    return TrainConfig(
        optim=OptimConfig(
            warmup_steps=10,
            decay_steps=1000,
            ema_decay=None if args.no_ema else 0.99,
            mu_dtype="bfloat16" if args.mu_bf16 else None,
            nu_dtype="bfloat16" if args.nu_bf16 else None,
        ),
        compute_dtype="bfloat16",
        lora=LORA_RULES if args.lora else (),
        train_only=(r"^(a|b)\.\d+$",) if args.lora else None,
        grads_in_compute_dtype=args.bf16_grads,
        microbatches=args.microbatches,
    )


def profile_steps(trainer, state, placed, n: int, wall_s: float) -> tuple[dict, object]:
    """Trace ``n`` training steps; where the device time of a step goes (`profile.summarise`)."""
    import tempfile
    from pathlib import Path

    try:
        from benchmarks import profile as kernels
    except ImportError:  # run as a script: benchmarks/ is on sys.path before the standard library
        import profile as kernels  # type: ignore[no-redef]

    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            for _ in range(n):
                state, m = trainer.step(state, placed)
                common.sync(m["loss"])
        events, lines = kernels.device_events(Path(d))
    r = kernels.summarise(events, lines, n, wall_s * 1e3)
    kernels.show("train step", r)
    return r, state


def main():
    p = argparse.ArgumentParser()
    add_args(p)
    p.add_argument("--steps", type=int, default=10)
    args = p.parse_args()

    cfg = model_config(args)
    gpu = jax.devices()[0].platform == "gpu"
    ceil = common.ceilings() if gpu else common.ceilings(n=1024, copy_gb=0.25)
    print(
        f"device {common.device_name()}  {cfg.name}  batch {args.batch}  "
        f"lora {args.lora}  remat {args.remat}  microbatches {args.microbatches}",
        flush=True,
    )
    print(f"ceilings: {ceil['matmul_bf16_tflops']:.0f} TFLOP/s, {ceil['copy_tb_s']:.2f} TB/s", flush=True)

    model = eqx.filter_jit(lambda k: zoo.build(cfg, key=k))(jr.key(0))
    model = prepare_model(model, args)
    tcfg = train_config(args)
    loss_fn = losses.vla_loss(ce_weight=1.0, flow_weight=10.0)
    trainer = Trainer(model, loss_fn, tcfg)
    state = trainer.init(donate=True)  # one copy of the weights on the device
    del model
    data = batch(cfg, args.batch)
    placed = jax.device_put(data)

    model_flops = 3 * args.batch * forward_flops(cfg)

    t0 = time.perf_counter()
    state, m = trainer.step(state, placed)
    common.sync(m["loss"])
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        state, m = trainer.step(state, placed)
        common.sync(m["loss"])
        times.append(time.perf_counter() - t0)
    step_s = float(np.median(times))
    mfu = model_flops / step_s / (ceil["matmul_bf16_tflops"] * 1e12)
    peak = common.peak_memory_gb()
    res = {
        "config": cfg.name,
        "batch": args.batch,
        "lora": args.lora,
        "remat": args.remat,
        "ema": not args.no_ema,
        "mu_bf16": args.mu_bf16,
        "nu_bf16": args.nu_bf16,
        "bf16_grads": args.bf16_grads,
        "microbatches": args.microbatches,
        "ce_chunk": args.ce_chunk,
        "ce_autodiff_grad": args.ce_autodiff_grad,
        "ce_every_position": args.ce_every_position,
        "ceilings": ceil,
        "compile_s": compile_s,
        "step_s_median": step_s,
        "step_s_min": float(np.min(times)),
        "samples_per_s": args.batch / step_s,
        "model_tflop_per_step": model_flops / 1e12,
        "mfu": mfu,
        "peak_memory_gb": peak,
        "loss": float(m["loss"]),
    }
    rows = [
        ("compile", f"{compile_s:.1f} s"),
        ("step", f"median {step_s * 1e3:.0f} ms  min {np.min(times) * 1e3:.0f} ms"),
        ("samples/s", f"{args.batch / step_s:.1f}"),
        (
            "model FLOPs/step",
            f"{model_flops / 1e12:.1f} TFLOP  MFU {mfu * 100:.1f} % of measured matmul peak",
        ),
        ("peak memory", f"{peak:.1f} GiB" if peak is not None else "n/a"),
        ("loss", f"{float(m['loss']):.3f}"),
    ]
    print(common.table(rows))
    if args.profile:
        res["profile"], state = profile_steps(trainer, state, placed, args.profile, step_s)
    mode = "lora" if args.lora else "full"
    print("saved", common.save(f"train_step_{mode}_{jax.devices()[0].platform}{args.tag}", res))


if __name__ == "__main__":
    main()
