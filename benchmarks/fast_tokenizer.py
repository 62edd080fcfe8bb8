"""FAST tokenizer benchmark (CPU): compression, round-trip error, encode + decode throughput.

    python benchmarks/fast_tokenizer.py            # full run, writes benchmarks/results/fast_tokenizer.json
    python benchmarks/fast_tokenizer.py --quick    # smaller sizes, for a smoke test

- Compression: FAST tokens per 1 s chunk vs naive per-dimension 256-bin tokens (T * D), on smooth
  synthetic trajectories at 15 Hz and 50 Hz with 7 and 14 dimensions; FAST is fitted on a training set
  and measured on held-out chunks (the FAST paper: 3.6x at 15 Hz on DROID, 13.2x at 50 Hz, 14-D);
  and on the simulator's scripted-expert demos (dishes_in_sink, Panda at 15 Hz, joint and ee control),
  normalised and chunked as recipes/experiment_data.py does, fitted on some demos, measured on others.
- Round-trip RMSE in normalised units at scale 10 (bound: 0.5 / scale per coefficient).
- Throughput: encode + decode of 10 000 chunks of 50 x 32 with `pi05.fast` (batched, vectorised, with
  its piece cache over the tokenizer's BPE cold (pieces, windows and zero runs forgotten; also
  with the unseen pieces' BPE on one thread), warm from other chunks, warm from the same chunks, and
  off) against the reference algorithm run per chunk (scipy DCT + `tokenizers` encode / decode +
  Python chr/ord), alternating in one process, best of 3; every variant must give the reference ids.
  The tables that depend only on the tokenizer (every pair's merge-crossing check, the zero-run
  tables) are built at load and kept by `clear()`: the load time from disk is reported next to the
  reference's (`tokenizers.Tokenizer.from_file`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import scipy
import scipy.fft
import tokenizers

from pi05 import fast

RESULTS = Path(__file__).resolve().parent / "results" / "fast_tokenizer.json"


def smooth_trajectories(
    rng: np.random.Generator, n: int, hz: int, dim: int, seconds: float = 1.0
) -> np.ndarray:
    """[n, T, dim] smooth chunks in about [-1, 1]: a few sinusoids below 2 Hz plus a slow drift,
    a little sensor noise, like normalised joint targets of a teleoperated arm."""
    t = np.arange(round(hz * seconds)) / hz
    k = 3
    freq = rng.uniform(0.1, 2.0, (n, 1, dim, k))
    phase = rng.uniform(0, 2 * np.pi, (n, 1, dim, k))
    amp = rng.uniform(0, 1, (n, 1, dim, k)) / np.arange(1, k + 1)
    x = (amp * np.sin(2 * np.pi * freq * t[None, :, None, None] + phase)).sum(-1)
    x += rng.uniform(-0.5, 0.5, (n, 1, dim)) * t[None, :, None]
    x /= np.abs(x).max(axis=(1, 2), keepdims=True).clip(1e-6)
    x *= rng.uniform(0.5, 1.0, (n, 1, 1))
    return x + rng.normal(0, 0.005, x.shape)


def reference_roundtrip(
    tok: fast.FastTokenizer, chunks: np.ndarray
) -> tuple[list[list[int]], np.ndarray, float, float]:
    """The reference processor's algorithm, one chunk at a time."""
    t0 = time.perf_counter()
    ids = []
    for c in chunks:
        coeff = np.around(scipy.fft.dct(c, axis=0, norm="ortho") * tok.scale)
        s = "".join(map(chr, np.maximum(coeff.flatten() - tok.min_token, 0).astype(int)))
        ids.append(tok.bpe.encode(s).ids)
    t1 = time.perf_counter()
    out = []
    t_dim, d = chunks.shape[1:]
    for i in ids:
        try:
            coeff = (np.array(list(map(ord, tok.bpe.decode(i)))) + tok.min_token).reshape(t_dim, d)
        except ValueError:
            coeff = np.zeros((t_dim, d))
        out.append(scipy.fft.idct(coeff / tok.scale, axis=0, norm="ortho"))
    t2 = time.perf_counter()
    return ids, np.stack(out), t1 - t0, t2 - t1


def _measure(train: np.ndarray, test: np.ndarray, naive: int) -> dict:
    """FAST fitted on `train`, measured on held-out `test`: tokens per chunk vs `naive`, round-trip error."""
    tok = fast.fit(train, vocab_size=1024, scale=10)
    ok = tok.representable_mask(test)
    ids = tok.encode(test, on_unrepresentable="clip")
    dec, valid = tok.decode(ids)
    n_tok = np.array([len(i) for i in ids])
    return {
        "naive_tokens": naive,
        "fast_tokens_mean": float(n_tok.mean()),
        "fast_tokens_p95": float(np.percentile(n_tok, 95)),
        "compression": float(naive / n_tok.mean()),
        "rmse": float(np.sqrt(np.mean((dec[ok] - test[ok]) ** 2))),
        "max_abs_err": float(np.abs(dec[ok] - test[ok]).max()),
        "heldout_representable": float(ok.mean()),
        "decoded_valid": float(valid.mean()),
    }


def compression(rng, n_train: int, n_test: int) -> list[dict]:
    rows = []
    for hz in (15, 50):
        for dim in (7, 14):
            train, test = (
                smooth_trajectories(rng, n_train, hz, dim),
                smooth_trajectories(rng, n_test, hz, dim),
            )
            rows.append({"hz": hz, "action_dim": dim, "time_horizon": hz, **_measure(train, test, hz * dim)})
    return rows


def _sim_task(control: str):
    if control == "joint":
        from embodiments.sim import household

        return household.make("dishes_in_sink")
    from recipes import experiment_control as ec  # Cartesian ("ee") control lives in the recipes

    return ec.make_task("dishes_in_sink", control)


def _sim_demos(task, control: str, n: int, seed: int) -> list[dict]:
    """Scripted-expert demos of dishes_in_sink in `control`."""
    if control == "joint":
        from embodiments.sim import demos

        return demos.generate("dishes_in_sink", n, seed=seed)
    from recipes import experiment_control as ec

    return ec.generate_demos(task, n, seed=seed)[0]


def sim_compression(n_train: int, n_test: int) -> list[dict]:
    """FAST on the simulator's scripted-expert demos (dishes_in_sink, Panda), normalised and chunked as
    recipes/experiment_data.py does: chunk-relative joint targets (joint control; the gripper stays
    absolute) or Cartesian steps (ee control), 1 %/99 % quantiles to [-1, 1], 1 s chunks at the
    robot's control rate. The ee row is left out where recipes.experiment_control is absent."""
    from pi05.data.episodes import Episode, chunk_actions
    from pi05.data.transforms import compute_stats, quantile_normalize

    rows = []
    for control in ("joint", "ee"):
        try:
            task = _sim_task(control)
        except ImportError as err:
            print(f"sim {control} control skipped: {err}")
            continue
        horizon = round(task.control_hz)
        rel = np.zeros(task.action_dim, bool)
        if control == "joint":  # recipes.experiment_data.relative_dims: joints, not base nor gripper
            rel[:-1] = True
            rel[:3] &= not task.robot.holonomic_base

        def chunks(n: int, seed: int, task=task, control=control, horizon=horizon, rel=rel) -> np.ndarray:
            out = []
            for d in _sim_demos(task, control, n, seed):
                ep = Episode.from_dict(d)
                c = np.stack([chunk_actions(ep.actions, t, horizon)[0] for t in range(ep.length)])
                c[..., rel] -= ep.state[:, None, rel]
                out.append(c)
            return np.concatenate(out)

        train, test = chunks(n_train, 0), chunks(n_test, 1)
        st = compute_stats([train.reshape(-1, task.action_dim)])
        q01, q99 = np.asarray(st["q01"]), np.asarray(st["q99"])
        train, test = quantile_normalize(train, q01, q99), quantile_normalize(test, q01, q99)
        rows.append(
            {
                "source": f"sim dishes_in_sink, {control} control, {n_train} train / {n_test} test demos",
                "hz": float(task.control_hz),
                "action_dim": task.action_dim,
                "time_horizon": horizon,
                "train_chunks": len(train),
                "test_chunks": len(test),
                **_measure(train, test, horizon * task.action_dim),
            }
        )
    return rows


def _best(f, repeats: int) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t0)
    return best, out


def load_times(tok: fast.FastTokenizer, repeats: int = 5) -> dict[str, float]:
    """Best-of-`repeats` seconds to load `tok` from disk: `fast.load` (ours, with the cache's tables)
    and `tokenizers.Tokenizer.from_file` (what the reference processor loads)."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        tok.save(d)
        ours, _ = _best(lambda: fast.load(d), repeats)
        reference, _ = _best(lambda: tokenizers.Tokenizer.from_file(str(Path(d) / "tokenizer.json")), repeats)
    return {"ours": ours, "reference": reference}


def throughput(rng, n: int, n_train: int, repeats: int) -> dict:
    """Ours and the reference loop in one process, alternating, best of `repeats`. Ours is timed with
    the piece cache cold (fresh), warm from other chunks of the same distribution (a data pipeline in
    its steady state), warm from the same chunks (a later epoch), and without the cache. The cheap,
    repeatable timings (decode, warm from the same chunks) take the best of 3 / 2 runs per repeat."""
    train = smooth_trajectories(rng, n_train, 50, 32)
    tok = fast.fit(train, vocab_size=2048, scale=10)
    test = smooth_trajectories(rng, n, 50, 32)
    test = test[tok.representable_mask(test)]
    other = smooth_trajectories(rng, n, 50, 32)
    other = other[tok.representable_mask(other)]
    plain = fast.FastTokenizer(tok.bpe, scale=10, vocab_size=2048, min_token=tok.min_token, cache=False)
    load_s = load_times(tok)
    cache = tok.bpe_cache
    assert cache is not None and cache.reason is None, cache and cache.reason
    t: dict[str, float] = {
        k: float("inf") for k in ("ref_enc", "ref_dec", "cold", "cold_1", "steady", "same", "plain", "dec")
    }
    same = True
    ref_ids, ref_acts, acts, valid = [], np.zeros(0), np.zeros(0), np.zeros(0, bool)
    threads = cache.threads
    for rep in range(repeats):
        ref_ids, ref_acts, re, rd = reference_roundtrip(tok, test)
        t["ref_enc"], t["ref_dec"] = min(t["ref_enc"], re), min(t["ref_dec"], rd)
        # Cold with the BPE of unseen pieces on one thread and on `threads`, in alternating order
        # (the first run after the reference loop meets fresh memory).
        for key, k in (("cold_1", 1), ("cold", threads))[:: 1 if rep % 2 else -1]:
            cache.threads = k
            cache.clear()
            dt, ids = _best(lambda: tok.encode(test), 1)
            t[key], same = min(t[key], dt), same and ids == ref_ids
        cache.threads = threads
        dt, ids = _best(lambda: tok.encode(test), 2)  # the cache now holds these chunks' pieces
        t["same"], same = min(t["same"], dt), same and ids == ref_ids
        cache.clear()
        tok.encode(other)
        dt, ids = _best(lambda: tok.encode(test), 1)
        t["steady"], same = min(t["steady"], dt), same and ids == ref_ids
        dt, ids = _best(lambda: plain.encode(test), 1)
        t["plain"], same = min(t["plain"], dt), same and ids == ref_ids
        dt, (acts, valid) = _best(lambda ids=ref_ids: tok.decode(ids), 3)
        t["dec"] = min(t["dec"], dt)
    ref = t["ref_enc"] + t["ref_dec"]
    return {
        "chunks": len(test),
        "shape": [50, 32],
        "repeats": repeats,
        # Loading the tokenizer from disk: ours builds tables that depend only on the tokenizer (the
        # merge-crossing check of every token pair, the zero-run tables), which `clear()` keeps, so
        # the cold encode does not pay them; the reference loads tokenizer.json alone.
        "ours_load_s": load_s["ours"],
        "reference_load_s": load_s["reference"],
        "reference_encode_s": t["ref_enc"],
        "reference_decode_s": t["ref_dec"],
        "ours_decode_s": t["dec"],
        "ours_encode_s": {
            "cache_cold": t["cold"],
            "cache_cold_bpe_one_thread": t["cold_1"],
            "cache_warm_other_chunks": t["steady"],
            "cache_warm_same_chunks": t["same"],
            "no_cache": t["plain"],
        },
        "speedup_decode": t["ref_dec"] / t["dec"],
        "speedup_encode": {k: t["ref_enc"] / t[k] for k in ("cold", "cold_1", "steady", "same", "plain")},
        "speedup_total": {k: ref / (t[k] + t["dec"]) for k in ("cold", "cold_1", "steady", "same", "plain")},
        "cache_entries_after_other_chunks": cache.num_entries,
        "ids_identical": bool(same),
        "max_abs_decode_diff": float(np.abs(acts - ref_acts).max()),
        "all_valid": bool(valid.all()),
        "fast_tokens_mean": float(np.mean([len(i) for i in ref_ids])),
        # Ours sends each batch of unseen pieces to tokenizers as this many inputs (one Rayon task
        # each: BPE on up to this many threads; "cache_cold_bpe_one_thread" uses 1); numpy's matmul
        # uses the BLAS threads. The reference loop is single-threaded.
        "bpe_inputs_per_call": cache.threads,
        "cpu_cores_available": len(os.sched_getaffinity(0)),
        "thread_env": {
            k: os.environ.get(k)
            for k in (
                "RAYON_NUM_THREADS",
                "TOKENIZERS_PARALLELISM",
                "OPENBLAS_NUM_THREADS",
                "OMP_NUM_THREADS",
            )
        },
        "load_avg_1m_after": os.getloadavg()[0],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description="FAST tokenizer benchmark (CPU)")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    n_train, n_test, n_tp, reps = (300, 100, 1000, 1) if args.quick else (2000, 500, 10000, 3)
    load_before = os.getloadavg()[0]
    comp = compression(rng, n_train, n_test)
    sim = sim_compression(*((4, 2) if args.quick else (24, 8)))
    tp = throughput(rng, n_tp, n_train, reps)

    print(f"{'Hz':>4} {'D':>3} {'naive':>6} {'FAST':>7} {'ratio':>6} {'RMSE':>8} {'max err':>8} {'repr.':>6}")
    for r in comp + sim:
        print(
            f"{r['hz']:>4.0f} {r['action_dim']:>3} {r['naive_tokens']:>6} {r['fast_tokens_mean']:>7.1f} "
            f"{r['compression']:>5.1f}x {r['rmse']:>8.4f} {r['max_abs_err']:>8.4f} "
            f"{r['heldout_representable']:>6.3f} {r.get('source', 'synthetic')}"
        )
    enc, sp = tp["ours_encode_s"], tp["speedup_total"]
    print(
        f"\n{tp['chunks']} chunks of 50x32, best of {tp['repeats']}: reference loop encode "
        f"{tp['reference_encode_s']:.2f} s + decode {tp['reference_decode_s']:.2f} s; ours decode "
        f"{tp['ours_decode_s']:.2f} s ({tp['speedup_decode']:.1f}x), encode: cache cold "
        f"{enc['cache_cold']:.2f} s ({sp['cold']:.1f}x total; BPE on one thread "
        f"{enc['cache_cold_bpe_one_thread']:.2f} s, {sp['cold_1']:.1f}x), warm from other chunks "
        f"{enc['cache_warm_other_chunks']:.2f} s ({sp['steady']:.1f}x), warm from the same chunks "
        f"{enc['cache_warm_same_chunks']:.2f} s ({sp['same']:.1f}x), no cache {enc['no_cache']:.2f} s "
        f"({sp['plain']:.1f}x); identical ids: {tp['ids_identical']}; load from disk: ours "
        f"{tp['ours_load_s']:.3f} s, reference tokenizer {tp['reference_load_s']:.3f} s"
    )
    result = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "load_avg_1m_before": load_before,
            "load_avg_1m_at_end": os.getloadavg()[0],
            "python": platform.python_version(),
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "tokenizers": tokenizers.__version__,
        },
        "compression": comp,
        "compression_sim": sim,
        "throughput": tp,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
