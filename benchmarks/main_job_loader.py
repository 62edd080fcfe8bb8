"""The main job's training loader: ms per batch of a finished run's data, with and without its caches.

    python benchmarks/main_job_loader.py RUN_DIR [--preset small] [--stage posttrain] [--batches 80]
        [--modes plain,memo,memo+cache]

RUN_DIR is a `pi05 run` directory with ``data/`` and ``tokenizers/`` (any preset's; the loader is built
with ``--preset``'s batch size and layout, as `recipes.experiment_train.train_stage` builds it). Each mode
times ``mixture.batch(step)`` (the per-example transforms + collate that the loader's worker threads run)
on one thread, first and last quarter of the batches separately: the first quarter shows a cold memo,
the last a warm one. Modes:

- ``plain``: the FAST tokenizer as loaded (one ~1.5 ms `encode` call per robot example);
- ``memo``: `pi05.fast_memo.MemoFast` (one memo for all stages);
- ``memo+cache``: the memo and one `pi05.data.episodes.EpisodeCache` for all sources, what `pi05 run`
  does (each source otherwise keeps its last 64 episodes and re-reads the rest).

``--iterate t1,t2,p2`` then times the whole `Loader.iterate` (prefetch included) over ``--batches``
batches after as many warm-up ones, in the memo+cache setting, for each listed pool: ``tN`` N threads,
``pN`` N forked worker processes (`Loader.processes`). Threads share one interpreter lock; processes
scale with the cores (session 23).

A small run directory (e.g. one made with ``--data-scale 0.01``) has few distinct chunks, so its memo
warms fast: the warm figure is what a long run reaches once every frame has been drawn once. Writes
``benchmarks/results/main_job_loader<tag>.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runs from a checkout as a script too
from benchmarks.common import RESULTS


def time_batches(mixture, n: int) -> list[float]:
    mixture.batch(0)  # episode cache, first-call costs
    out = []
    for i in range(1, n + 1):
        t0 = time.perf_counter()
        mixture.batch(i)
        out.append(time.perf_counter() - t0)
    return out


MODES = ("plain", "memo", "memo+cache")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--preset", default="small", help="a preset name, or 'run': RUN_DIR/preset.json")
    ap.add_argument("--stage", default="posttrain", choices=["pretrain", "posttrain"])
    ap.add_argument("--batches", type=int, default=80)
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--tag", default="")
    ap.add_argument("--iterate", default="", help="pools to time through Loader.iterate, e.g. t1,t2,p2")
    args = ap.parse_args(argv)
    if args.batches < 4:
        raise SystemExit(f"--batches: expected >= 4, got {args.batches}")
    modes = args.modes.split(",")
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise SystemExit(f"--modes: expected some of {list(MODES)}, got {bad}")
    from pi05 import fast as fast_mod
    from recipes import experiment, experiment_train

    if args.preset == "run":
        p = experiment.Preset.from_dict(json.loads((args.run / "preset.json").read_text()))
    else:
        p = experiment.preset(args.preset)
    meta = json.loads((args.run / "data" / "meta.json").read_text())
    stats = json.loads((args.run / "tokenizers" / "stats.json").read_text())
    fast = fast_mod.load(args.run / "tokenizers" / "fast")
    st = experiment._stage_for(experiment.variant("pi05"), args.stage, p)
    cfg = experiment_train.model_config(p)
    results = {}
    q = args.batches // 4
    for mode in modes:
        tok, cache = fast, None
        if mode != "plain":
            from pi05.fast_memo import MemoFast

            tok = MemoFast(fast)
        if mode == "memo+cache":
            from pi05.data.episodes import EpisodeCache

            cache = EpisodeCache()
        # fresh sources per mode: no episode cache carries over from the mode before
        mix = experiment_train.stage_loader(
            p, st, cfg, args.run / "data", meta, stats, tok, episode_cache=cache
        ).mixture
        ts = time_batches(mix, args.batches)
        r = results[mode] = {
            "ms_per_batch_first_quarter": 1e3 * sum(ts[:q]) / q,
            "ms_per_batch_last_quarter": 1e3 * sum(ts[-q:]) / q,
        }
        if tok is not fast:
            r["fast_memo"] = tok.stats()
        if cache is not None:
            r["episode_cache"] = cache.stats()
        print(
            f"{mode:>10}: first {q} batches {r['ms_per_batch_first_quarter']:.1f} ms/batch, "
            f"last {q} {r['ms_per_batch_last_quarter']:.1f} ms/batch "
            f"{r.get('fast_memo', '')} {r.get('episode_cache', '')}"
        )
    pools = [x for x in args.iterate.split(",") if x]
    bad = [x for x in pools if x[:1] not in ("t", "p") or not x[1:].isdigit() or int(x[1:]) < 1]
    if bad:
        raise SystemExit(f"--iterate: expected tN / pN (N >= 1) items, got {bad}")
    iterate = {}
    for pool in pools:
        from pi05.data.episodes import EpisodeCache
        from pi05.data.mixture import Loader
        from pi05.fast_memo import MemoFast

        tok, cache = MemoFast(fast), EpisodeCache()
        base = experiment_train.stage_loader(
            p, st, cfg, args.run / "data", meta, stats, tok, episode_cache=cache
        )
        n = int(pool[1:])
        loader = Loader(
            base.mixture,
            prefetch=4,
            workers=n if pool[0] == "t" else 1,
            processes=n if pool[0] == "p" else 0,
            counted=base.counted,
            batch_transform=base.batch_transform,
        )
        it = loader.iterate(0)
        for _ in range(args.batches):  # warm-up: the memo, the caches, the workers' start
            next(it)
        t0 = time.perf_counter()
        for _ in range(args.batches):
            next(it)
        ms = 1e3 * (time.perf_counter() - t0) / args.batches
        it.close()
        iterate[pool] = {"ms_per_batch": ms, "fast_memo": tok.stats(), "episode_cache": cache.stats()}
        print(f"iterate {pool:>4}: {ms:.1f} ms/batch, {args.batches} batches after {args.batches} warm-up")
    command = " ".join(["python benchmarks/main_job_loader.py", *(sys.argv[1:] if argv is None else argv)])
    out = {
        "benchmark": "main_job_loader",
        "command": command,
        "machine": f"{platform.machine()} CPU, {os.cpu_count()} cores, Python {platform.python_version()}",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "run": str(args.run),
        "preset": args.preset,
        "stage": args.stage,
        "batch_size": p.batch_size,
        "batches": args.batches,
        "results": results,
        "iterate": iterate,
    }
    path = RESULTS / f"main_job_loader{args.tag}.json"
    path.write_text(json.dumps(out, indent=1))
    print(f"wrote {path}")
    return out


if __name__ == "__main__":
    main()
