"""Copies the robot files the simulator loads into a folder that stands in for example-robot-data.

    python scripts/pack_sim_assets.py                 # -> .simdata (ignored by git)
    PI05_ROBOT_DATA=$PWD/.simdata python benchmarks/sim.py --part gpu

The sim (embodiments/sim/robots.py) reads each robot's URDF and drops its meshes before MuJoCo sees
it, so only the URDF files are needed: a few hundred KiB instead of the package's ~100 MiB of meshes.
The folder mirrors `<example-robot-data>/robots/...`, so `embodiments.urdf.example_robot_data_dir`
finds it through `$PI05_ROBOT_DATA`. After copying, the script builds every sim robot from the
packed folder (a fresh interpreter with the override set) to prove nothing else is read.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

CHECK = (
    "from embodiments.sim import robots\n"
    "for n in robots.ROBOTS: print(n, robots.robot_model(n).nq, flush=True)\n"
    "from embodiments import urdf; print('robot data:', urdf.example_robot_data_dir())\n"
)


def pack(out: pathlib.Path) -> list[str]:
    from embodiments.sim import robots
    from embodiments.urdf import ENV_OVERRIDE, example_robot_data_dir

    if os.environ.get(ENV_OVERRIDE):
        raise SystemExit(f"unset {ENV_OVERRIDE} to pack from the installed example-robot-data")
    src = example_robot_data_dir()
    files = sorted({r.urdf for r in robots.ROBOTS.values()})
    if out.exists():
        shutil.rmtree(out)
    for rel in files:
        dst = out / "robots" / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src / "robots" / rel, dst)
    (out / "MANIFEST.json").write_text(json.dumps({"source": str(src), "files": files}, indent=1))
    return files


def check(out: pathlib.Path) -> str:
    env = {**os.environ, "PI05_ROBOT_DATA": str(out), "PYTHONPATH": str(ROOT)}
    res = subprocess.run(
        [sys.executable, "-c", CHECK], env=env, capture_output=True, text=True, cwd=ROOT, check=False
    )
    if res.returncode:
        raise SystemExit(f"packed folder {out} does not load:\n{res.stderr}")
    return res.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / ".simdata"))
    out = pathlib.Path(ap.parse_args().out).resolve()
    files = pack(out)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(f"packed {len(files)} files ({size / 1024:.0f} KiB) into {out}: {files}")
    print(check(out), end="")


if __name__ == "__main__":
    main()
