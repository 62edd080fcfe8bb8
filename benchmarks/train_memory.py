"""Train-step memory from the compiler, without allocating the model: full fine-tuning and LoRA.

    python benchmarks/train_memory.py                        # full FT and LoRA, full size, batch 32
    python benchmarks/train_memory.py --modes lora --depth 2 # fewer layers: extrapolated per layer
    python benchmarks/train_memory.py --config pi05-dummy --batch 2 --modes full,lora

The state and the batch are abstract (`jax.eval_shape`); the step that `benchmarks/train_step.py` runs
(the same options, see `train_step.add_args`) is lowered and compiled for the CPU backend, and XLA's
`memory_analysis()` gives the argument, output, alias (donated) and temporary bytes. Peak ≈ arguments +
outputs − aliased + temporaries. The CPU compiler schedules and fuses differently from the GPU one, and
cuDNN attention does not exist on the CPU (`--attn cudnn` is compiled as the XLA attention), so the
numbers are estimates of the GPU peak; their differences between options are what this tool is for.

`--depth N` compiles with N and 2N backbone layers (SigLIP and expert scaled in proportion: N = 2 gives
SigLIP 3, Gemma 2, expert 2) and extrapolates every byte count linearly to the real depth (18).
`--top K` lists the K largest buffers of the compiled program (from XLA's buffer-assignment dump).
Writes benchmarks/results/train_memory_<tag or cpu>.json with the command.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import sys
import tempfile
import time
from pathlib import Path

_DUMP = tempfile.mkdtemp(prefix="train_memory_")
# Must be set before jax initialises its backends: the buffer-assignment dump names the biggest buffers.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + f" --xla_dump_to={_DUMP} --xla_dump_hlo_module_re=.*step_fn.* "
)
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import jax.random as jr  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
import train_step  # noqa: E402

from pi05.train import losses, sharding  # noqa: E402
from pi05.train.step import Trainer  # noqa: E402
from recipes import zoo  # noqa: E402

GB = 1e9


def with_depth(cfg, depth: int | None):
    """Every stack scaled by depth / backbone depth (SigLIP 27 : Gemma 18 kept): exact extrapolation."""
    if depth is None:
        return cfg
    rep = dataclasses.replace

    def scaled(c):
        d = c.depth * depth / cfg.backbone.depth
        if d != int(d):
            raise ValueError(
                f"--depth: expected a value that scales depth {c.depth} to an integer "
                f"(a multiple of {cfg.backbone.depth} / gcd), got {depth}"
            )
        return rep(c, depth=int(d))

    return rep(
        cfg,
        vision=scaled(cfg.vision),
        backbone=scaled(cfg.backbone),
        expert=None if cfg.expert is None else scaled(cfg.expert),
    )


def abstract_batch(cfg, b: int):
    data = train_step.batch(dataclasses.replace(cfg, cameras=cfg.cameras[:1]), 1)
    cams = {
        c: jax.ShapeDtypeStruct((b, *data["images"][cfg.cameras[0]].shape[1:]), jnp.float32)
        for c in cfg.cameras
    }
    out = {
        k: jax.ShapeDtypeStruct((b, *v.shape[1:]), v.dtype)
        for k, v in data.items()
        if k not in ("images", "image_masks")
    }
    out["images"] = cams
    out["image_masks"] = {c: jax.ShapeDtypeStruct((b,), jnp.bool_) for c in cfg.cameras}
    return out


def _dump_file(suffix: str, after: set[Path]) -> Path | None:
    files = set(Path(_DUMP).glob(f"*{suffix}")) - after
    return max(files, key=lambda p: p.stat().st_mtime) if files else None


_ROW = re.compile(r"^\s*[\d.]+\w+\(\s*\d+%\);\s*([\d.]+)(\w+);\s*(\d+);\s*(\d+);\s*(.*)$")
_UNIT = {"B": 1, "KiB": 2**10, "MiB": 2**20, "GiB": 2**30}


def largest_buffers(path: Path | None, k: int) -> list[dict]:
    """The k biggest slices of the temporary allocation (XLA's memory-usage report): size and the shapes
    of the values that share the slice over the program (one of them is live at a time)."""
    if path is None or k <= 0:
        return []
    rows = []
    for line in path.read_text().splitlines():
        m = _ROW.match(line)
        if m:
            size = float(m.group(1)) * _UNIT.get(m.group(2), 1)
            rows.append({"size_gb": size / GB, "n_values": int(m.group(4)), "shapes": m.group(5)[:300]})
        elif rows and line.strip().startswith("The rest"):
            break  # the first table is the big (temporary) allocation; later ones are parameters
    return rows[:k]


_PEAK = re.compile(r"^      ((?:[│ ]   )*)[├└]── (.+?) \([\d.]+%, total: ([\d ]+) bytes")


def peak_breakdown(path: Path | None, k: int, min_gb: float = 0.2) -> dict:
    """What is live at the peak of the schedule (XLA's live-range dump): the state arguments summed, and
    the k biggest other producers (jax op paths, e.g. ``transpose(jvp())/while``) with their children
    of at least ``min_gb`` (the ops inside a loop body, say), three levels deep."""
    if path is None:
        return {}
    text = path.read_text()
    m = re.search(r"Stack trace breakdown for peak usage: ([\d ]+) bytes", text)
    if m is None:
        return {}
    total, state, batch, rest = int(m.group(1).replace(" ", "")), 0, 0, []
    for line in text[m.end() :].splitlines():
        e = _PEAK.match(line)
        if not e:
            continue
        depth = len(e.group(1)) // 4  # 0: an entry right under the entry computation
        name, size = e.group(2), int(e.group(3).replace(" ", ""))
        if depth == 0:
            if name.startswith("state."):
                state += size
            elif name == "batch":
                batch += size
            else:
                rest.append({"name": name[:160], "gb": size / GB, "children": []})
        elif 0 < depth <= 3 and rest and rest[-1]["name"] != "batch" and size / GB >= min_gb:
            rest[-1]["children"].append({"depth": depth, "name": name[:160], "gb": size / GB})
    rest.sort(key=lambda r: -r["gb"])
    return {"live_peak_gb": total / GB, "state_gb": state / GB, "batch_gb": batch / GB, "top": rest[:k]}


def analyse(args, mode: str, depth: int | None) -> dict:
    """Compile the step for one mode at one depth; the compiler's byte counts."""
    a = argparse.Namespace(**vars(args))
    a.lora = mode == "lora"
    cfg = with_depth(train_step.model_config(a), depth)
    if cfg.attn_impl == "cudnn":  # no cuDNN on the CPU backend: compile the XLA attention instead
        cfg = dataclasses.replace(cfg, attn_impl="xla")
    tcfg = train_step.train_config(a)
    loss_fn = losses.vla_loss(ce_weight=1.0, flow_weight=10.0)
    holder = {}

    def make():
        model = train_step.prepare_model(zoo.build(cfg, key=jr.key(0)), a)
        trainer = Trainer(model, loss_fn, tcfg)
        holder["trainer"] = trainer
        return trainer._init(trainer._params)

    state = jax.eval_shape(make)
    trainer = holder.pop("trainer")
    trainer._params = None  # tracers of the eval_shape trace: never to be used
    shard = trainer.state_shardings(state)
    step = jax.jit(
        trainer._step_fn,
        in_shardings=(shard, sharding.batch_sharding(trainer.mesh)),
        out_shardings=(shard, sharding.replicated(trainer.mesh)),
        donate_argnums=(0,),
    )
    before = set(Path(_DUMP).glob("*.txt"))
    t0 = time.perf_counter()
    compiled = step.lower(state, abstract_batch(cfg, args.batch)).compile()
    compile_s = time.perf_counter() - t0
    ma = compiled.memory_analysis()
    arg, out, alias, temp = (
        ma.argument_size_in_bytes,
        ma.output_size_in_bytes,
        ma.alias_size_in_bytes,
        ma.temp_size_in_bytes,
    )

    def nbytes(tree):
        return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))

    trainable = eqx.filter(state.params, trainer.mask)
    return {
        "depth": depth,
        "compile_s": compile_s,
        "argument_gb": arg / GB,
        "output_gb": out / GB,
        "alias_gb": alias / GB,
        "temp_gb": temp / GB,
        "peak_gb": (arg + out - alias + temp) / GB,
        "params_gb": nbytes(state.params) / GB,
        "trainable_gb": nbytes(trainable) / GB,
        "opt_state_gb": nbytes(state.opt_state) / GB,
        "ema_gb": nbytes(state.ema) / GB,
        "largest": largest_buffers(_dump_file("memory-usage-report.txt", before), args.top),
        "at_peak": peak_breakdown(_dump_file("live-range.txt", before), args.top),
    }


KEYS = ("argument_gb", "output_gb", "alias_gb", "temp_gb", "peak_gb", "params_gb", "opt_state_gb", "ema_gb")


def extrapolate(lo: dict, hi: dict, n: int, depth: int) -> dict:
    """Linear in depth: byte counts at n and 2n backbone layers (other stacks in proportion) → depth."""
    return {k: lo[k] + (hi[k] - lo[k]) / n * (depth - n) for k in KEYS}


def main():
    p = argparse.ArgumentParser()
    train_step.add_args(p)
    p.add_argument("--modes", default="full,lora")
    p.add_argument("--depth", type=int, default=None, help="compile with N and 2N layers, extrapolate")
    p.add_argument("--top", type=int, default=12)
    args = p.parse_args()

    print(
        f"{args.config}  batch {args.batch}  remat {args.remat}  attn {args.attn}  (CPU compile)", flush=True
    )
    results, rows = {}, []
    for mode in args.modes.split(","):
        if args.depth is None:
            r = analyse(args, mode, None)
        else:
            cfg = train_step.model_config(args)
            lo, hi = analyse(args, mode, args.depth), analyse(args, mode, 2 * args.depth)
            r = {**extrapolate(lo, hi, args.depth, cfg.backbone.depth), "from": [lo, hi]}
            r["largest"], r["at_peak"] = hi["largest"], hi["at_peak"]
            r["compile_s"] = lo["compile_s"] + hi["compile_s"]
        results[mode] = r
        rows.append(
            (
                mode,
                f"peak {r['peak_gb']:.2f} GB = args {r['argument_gb']:.2f} + out {r['output_gb']:.2f} "
                f"- alias {r['alias_gb']:.2f} + temp {r['temp_gb']:.2f}  "
                f"(params {r['params_gb']:.2f}, opt {r['opt_state_gb']:.2f}, ema {r['ema_gb']:.2f}; "
                f"compile {r['compile_s']:.0f} s)",
            )
        )
        print(common.table(rows[-1:]), flush=True)
        pk = r.get("at_peak") or {}
        if pk:
            print(
                f"  live at the schedule's peak {pk['live_peak_gb']:.2f} GB: state {pk['state_gb']:.2f} GB, "
                f"batch {pk['batch_gb']:.2f} GB, then:"
            )
            for t in pk["top"]:
                if t["gb"] >= 0.05:
                    print(f"    {t['gb']:7.3f} GB  {t['name']}")
                for c in t["children"]:
                    print(f"    {c['gb']:7.3f} GB  {'  ' * c['depth']}{c['name']}")
        print("  largest slots of the temporary allocation:")
        for buf in r["largest"]:
            print(f"    {buf['size_gb']:7.3f} GB  ({buf['n_values']} values)  {buf['shapes'][:150]}")
    print(common.table(rows))
    opts = {k: v for k, v in vars(args).items() if k not in ("tag",)}
    print("saved", common.save(f"train_memory_cpu{args.tag}", {"options": opts, "modes": results}))


if __name__ == "__main__":
    main()
