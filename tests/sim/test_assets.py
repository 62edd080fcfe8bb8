"""`PI05_ROBOT_DATA` overrides the example-robot-data lookup, and the folder packed by
scripts/pack_sim_assets.py holds everything the sim robots load (what a bare GPU machine gets)."""

import importlib.util
import pathlib

import pytest

from embodiments import urdf
from embodiments.sim import robots

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture
def fresh_lookup():
    urdf.example_robot_data_dir.cache_clear()
    yield
    urdf.example_robot_data_dir.cache_clear()


def _pack_module():
    spec = importlib.util.spec_from_file_location("pack_sim_assets", ROOT / "scripts" / "pack_sim_assets.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_override_must_hold_robots(fresh_lookup, monkeypatch, tmp_path):
    monkeypatch.setenv(urdf.ENV_OVERRIDE, str(tmp_path))
    with pytest.raises(FileNotFoundError, match="PI05_ROBOT_DATA"):
        urdf.example_robot_data_dir()


def test_packed_folder_builds_every_sim_robot(fresh_lookup, monkeypatch, tmp_path):
    monkeypatch.delenv(urdf.ENV_OVERRIDE, raising=False)
    files = _pack_module().pack(tmp_path / "simdata")
    assert sorted(files) == sorted({r.urdf for r in robots.ROBOTS.values()})
    size = sum(p.stat().st_size for p in (tmp_path / "simdata").rglob("*") if p.is_file())
    assert size < 1 << 20  # URDFs only, no meshes
    urdf.example_robot_data_dir.cache_clear()
    monkeypatch.setenv(urdf.ENV_OVERRIDE, str(tmp_path / "simdata"))
    assert urdf.example_robot_data_dir() == (tmp_path / "simdata").resolve()
    for r in robots.ROBOTS.values():
        assert robots.urdf_path(r.urdf).is_relative_to(tmp_path)
        m = robots.build_robot(r).compile()
        assert m.nu == robots.robot_model(r.name).nu
