"""The `pi05` console script: zoo, robots, tour."""

from __future__ import annotations

import numpy as np
import pytest

from recipes import cli


def test_zoo(capsys):
    cli.main(["zoo", "pi05-dummy"])
    out = capsys.readouterr().out
    assert "pi05-dummy" in out and "576,928" in out


def test_robots(capsys):
    cli.main(["robots"])
    out = capsys.readouterr().out
    assert "panda" in out.lower()


def test_mask_picture_groups_and_errors():
    m = np.tril(np.ones((6, 6), bool))
    pic = cli.mask_picture(m, [("prompt", 4), ("actions", 2)])
    rows = pic.splitlines()
    assert rows[0] == "P #....." and rows[5] == "A ######"
    with pytest.raises(ValueError, match="groups cover"):
        cli.mask_picture(m, [("prompt", 3)])


@pytest.mark.slow
def test_tour(tmp_path, capsys):
    res = cli.tour(tmp_path)
    out = capsys.readouterr().out
    assert "attention mask" in out and (tmp_path / "attention_mask.png").exists()
    m, groups = res["mask"], dict(res["groups"])
    a0 = m.shape[0] - groups["actions"]
    assert not m[:a0, a0:].any(), "nothing in the prefix may attend to the action suffix"
    assert m[a0:, :a0].all(), "the actions see the images, the prompt and the subtask"
    assert res["counts"]["total"] == 576_928


def test_unknown_command_exits():
    with pytest.raises(SystemExit):
        cli.main(["fly"])


def test_run_set_needs_its_own_directory(capsys):
    with pytest.raises(SystemExit):
        cli.main(["run", "--set", "posttrain_steps=10"])
    assert "--set needs --out" in capsys.readouterr().err
