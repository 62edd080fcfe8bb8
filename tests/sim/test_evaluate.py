"""Evaluator contract: bad chunks and NaN actions are errors naming them; NaN never reaches physics."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from embodiments.sim import host, household, robots
from recipes import evaluate


def test_robots_load_with_layout():
    for name, r in robots.ROBOTS.items():
        m = robots.robot_model(name)
        names = [m.actuator(i).name for i in range(m.nu)]
        assert set(r.arm_joints) <= set(names) and set(r.gripper_joints) <= set(names)
        cams = [m.camera(i).name for i in range(m.ncam)]
        assert r.wrist_camera in cams
    assert robots.TIAGO.action_dim == 12 and robots.PANDA.action_dim == 8


@functools.cache
def lang():
    return household.make("language_following", image_size=8)


def test_wrong_chunk_shape_is_named():
    t = lang()
    bad = lambda obs, key: jnp.zeros((obs["state"].shape[0], 1, t.action_dim + 2))
    with pytest.raises(ValueError, match="policy chunk: expected shape"):
        evaluate.run(
            evaluate.EvalConfig(task="language_following", n_episodes=2, horizon=2, image_size=8), bad, task=t
        )


def test_nan_actions_raise_and_stay_out_of_physics():
    t = lang()
    nan = lambda obs, key: jnp.full((obs["state"].shape[0], 1, t.action_dim), jnp.nan)
    with pytest.raises(ValueError, match="non-finite"):
        evaluate.run(
            evaluate.EvalConfig(task="language_following", n_episodes=2, horizon=3, image_size=8), nan, task=t
        )
    sim = host.HostSim(t)
    s = sim.reset(jax.random.split(jax.random.key(0), 2))
    q0 = s.data.qpos.copy()
    s = sim.step(s, np.full((2, t.action_dim), np.nan, np.float32))
    assert np.all(np.isfinite(s.data.qpos)) and np.abs(s.data.qpos - q0).max() < 0.05
    assert s.nan_actions.tolist() == [1, 1]


def test_summary_and_chart(tmp_path):
    t = lang()
    res = evaluate.run(
        evaluate.EvalConfig(task="language_following", n_episodes=2, horizon=2, image_size=8),
        evaluate.expert_policy(t),
        task=t,
    )
    s = evaluate.summarise(res)
    assert 0 <= s["progress"] <= 1 and s["n"] == 2
    lo, hi = evaluate.wilson(9, 10)
    assert 0.55 < lo < 0.9 < hi <= 1.0
    for k, n in ((0, 15), (15, 15), (0, 1)):  # the ends are exact, never -0.00 or 1.0000001
        lo, hi = evaluate.wilson(k, n)
        assert 0.0 <= lo <= hi <= 1.0 and (lo == 0.0 if k == 0 else hi == 1.0)
        assert f"{lo:.2f}" != "-0.00"
    with pytest.raises(ValueError, match="wilson"):
        evaluate.wilson(3, 2)
    evaluate.bar_chart([s], tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 1000


@pytest.mark.slow
def test_mjx_loop_matches_contract():
    """The jitted MJX loop (compiles for ~2 min on this CPU): finite, rubric in range."""
    t = household.make("language_following", image_size=8)
    res = evaluate.run(
        evaluate.EvalConfig(task="language_following", n_episodes=2, horizon=2, backend="mjx", image_size=8),
        evaluate.random_policy(t),
    )
    r = res["rubric"]
    assert np.all((r["points"] >= 0) & (r["points"] <= r["max_points"]))
    assert np.all(np.isfinite(res["video_qpos"]))


def test_blind_policies_get_no_images_and_the_same_rollout():
    """A policy marked `evaluate.blind` is shown the state without rendering; its rollout is unchanged."""
    t = lang()
    seen = []

    def make(mark: bool):
        def policy(obs, key):
            seen.append(sorted(k for k in obs if k != "prompt"))
            b = obs["state"].shape[0]
            return (
                jax.random.uniform(key, (b, 1, t.action_dim), minval=-0.2, maxval=0.2)
                + obs["state"][:, None, : t.action_dim]
            )

        return evaluate.blind(policy) if mark else policy

    cfg = evaluate.EvalConfig(task="language_following", n_episodes=2, horizon=3, image_size=8)
    a, b = (evaluate.run(cfg, make(m), task=t) for m in (False, True))
    assert seen[0] == ["images", "sim", "state"] and seen[-1] == ["sim", "state"]
    np.testing.assert_array_equal(a["video_qpos"], b["video_qpos"])
    assert getattr(evaluate.random_policy(t), "blind", False)
    assert getattr(evaluate.expert_policy(t), "blind", False)
