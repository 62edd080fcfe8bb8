"""Shared benchmark helpers: timing with device sync, hardware ceilings, results files."""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

RESULTS = Path(__file__).resolve().parent / "results"


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', d.platform)}"


def sync(x):
    return jax.block_until_ready(x)


def timeit(fn, *args, warmup: int = 3, iters: int = 20) -> dict[str, float]:
    """Median / min wall time in ms of `fn(*args)`, synchronised, after `warmup` calls."""
    for _ in range(warmup):
        sync(fn(*args))
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        sync(fn(*args))
        times.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": statistics.median(times), "min_ms": min(times), "iters": iters}


def ceilings(n: int = 8192, copy_gb: float = 2.0) -> dict[str, float]:
    """Measured bf16 matmul TFLOP/s (n³) and device copy bandwidth (bytes read + written)."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.bfloat16)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.bfloat16)
    mm = jax.jit(lambda a, b: a @ b)
    t = timeit(mm, a, b, warmup=3, iters=10)
    tflops = 2 * n**3 / (t["min_ms"] * 1e-3) / 1e12
    x = jnp.ones((int(copy_gb * 2**30) // 4,), jnp.float32)
    cp = jax.jit(lambda x: x * 1.0001)  # one read + one write of every byte
    tc = timeit(cp, x, warmup=3, iters=10)
    bw = 2 * x.size * 4 / (tc["min_ms"] * 1e-3) / 1e12
    del a, b, x
    return {"matmul_bf16_tflops": tflops, "copy_tb_s": bw}


def peak_memory_gb() -> float | None:
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**30


def save(name: str, payload: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    payload = {
        "device": device_name(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "command": "python " + " ".join(sys.argv),
        # Compiler flags change the numbers (e.g. --xla_gpu_enable_triton_gemm=false); keep them with them.
        "xla_flags": os.environ.get("XLA_FLAGS"),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        **payload,
    }
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(payload, indent=1))
    return path


def table(rows: list[tuple[str, str]]) -> str:
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def use_conv_stem() -> None:
    """The patch embedding as `lax.conv_general_dilated` (the layout before session 24), for an A/B."""
    from pi05 import siglip
    from pi05.nn.layers import expand_to

    def stem(self, images):
        dt = images.dtype
        x = jax.lax.conv_general_dilated(
            images,
            self.patch_kernel.astype(dt),
            window_strides=(self.patch_size, self.patch_size),
            padding="VALID",
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )
        return x + expand_to(self.patch_bias.astype(dt), 4)

    siglip.Siglip.stem = stem
