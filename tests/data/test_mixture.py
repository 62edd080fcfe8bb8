"""Mixture: drawn proportions match weights, batches are a pure function of (seed, step), and bad
data is reported with its origin."""

import numpy as np
import pytest

from pi05.data import (
    DataError,
    Episode,
    EpisodeDir,
    Kind,
    Loader,
    Mixture,
    RobotDataset,
    Source,
    synthetic,
    write_episodes,
)
from pi05.data.transforms import Cameras, Compose, PadTo


def test_drawn_proportions_match_weights():
    srcs = synthetic.sources(horizon=4, episodes=2)
    mix = Mixture(srcs, batch_size=64, seed=1)
    counts = np.zeros(len(srcs))
    for step in range(100):
        counts += np.bincount(mix.draw(step), minlength=len(srcs))
    frac = counts / counts.sum()
    np.testing.assert_allclose(frac, mix.probs, atol=0.01)  # 6400 draws: 3 sigma ~ 0.017 for p = 0.3


def test_batches_are_pure_functions_of_seed_and_step():
    srcs = synthetic.sources(horizon=4, episodes=2, kinds=("MM", "ME"))
    a = Mixture(srcs, batch_size=8, seed=3).batch(5)
    b = Mixture(srcs, batch_size=8, seed=3).batch(5)
    c = Mixture(srcs, batch_size=8, seed=4).batch(5)
    assert all(np.array_equal(x, y) for x, y in zip(a["state"], b["state"], strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a["state"], c["state"], strict=True))


def test_loader_prefetch_order_and_resumable_counts():
    srcs = synthetic.sources(horizon=4, episodes=2, kinds=("MM", "WD"))
    tf = Compose(
        [Cameras(["base_0_rgb", "left_wrist_0_rgb"], 16), PadTo(state_dim=6, action_dim=4, horizon=4)]
    )
    mix = Mixture(srcs, batch_size=4, seed=0, transform=tf)
    loader = Loader(mix, prefetch=3, workers=2)
    got = []
    for step, batch in loader.iterate(2):
        got.append((step, batch["actions"]))
        if step == 5:
            break
    assert [s for s, _ in got] == [2, 3, 4, 5]
    for s, acts in got:
        np.testing.assert_array_equal(acts, mix.batch(s)["actions"])
    assert sum(loader.state()["counts"].values()) == 16
    fresh = Loader(mix)
    fresh.load_state(loader.state())
    assert fresh.counts == loader.counts
    with pytest.raises(DataError, match="unknown source names"):
        fresh.load_state({"counts": {"nope": 1}})


def test_missing_cameras_get_masks():
    srcs = synthetic.sources(horizon=4, episodes=1, kinds=("WD",))
    ex = Mixture(srcs, batch_size=2, transform=Cameras(["base_0_rgb", "left_wrist_0_rgb"], 16)).batch(0)
    assert ex["image_masks"]["base_0_rgb"].all() and not ex["image_masks"]["left_wrist_0_rgb"].any()
    assert (
        ex["images"]["left_wrist_0_rgb"].shape == (2, 16, 16, 3)
        and ex["images"]["left_wrist_0_rgb"].max() == 0
    )


def _ep(**kw):
    base = dict(
        images={"cam": np.zeros((5, 8, 8, 3), np.uint8)},
        state=np.zeros((5, 2), np.float32),
        actions=np.zeros((5, 3), np.float32),
        prompt="p",
        embodiment="toy",
        where="ep-file-7",
    )
    return Episode(**{**base, **kw})


def test_bad_data_is_reported_with_origin(tmp_path):
    nan = np.zeros((5, 3), np.float32)
    nan[2, 1] = np.nan
    with pytest.raises(
        DataError, match=r"ep-file-7: actions has 1 non-finite values \(first at step 2, dim 1\)"
    ):
        RobotDataset([_ep(actions=nan)], horizon=2).sample(np.random.default_rng(0))
    # action dim mismatch against the dataset's declared dims
    write_episodes(tmp_path / "ok", [_ep(), _ep()])
    meta = (tmp_path / "ok/meta.json").read_text().replace('"action_dim": 3', '"action_dim": 7')
    (tmp_path / "ok/meta.json").write_text(meta)
    with pytest.raises(DataError, match=r"episode_000000.npz: action dim: expected 7 for 'toy', got 3"):
        EpisodeDir(tmp_path / "ok")[0]
    # missing camera
    write_episodes(tmp_path / "cam", [_ep()])
    meta = (
        (tmp_path / "cam/meta.json")
        .read_text()
        .replace('"cameras": [\n  "cam"\n ]', '"cameras": ["cam", "wrist"]')
    )
    (tmp_path / "cam/meta.json").write_text(meta)
    with pytest.raises(DataError, match="missing camera 'wrist'"):
        EpisodeDir(tmp_path / "cam")[0]
    # empty dataset
    with pytest.raises(DataError, match="empty dataset"):
        RobotDataset([], horizon=2, name="my-empty-source")
    # unknown source name in a weight override
    srcs = synthetic.sources(horizon=2, episodes=1, kinds=("MM",))
    with pytest.raises(DataError, match=r"weights\['synthetic-xx'\].*unknown source name"):
        Mixture(srcs, batch_size=2, weights={"synthetic-xx": 1.0})


def test_bad_example_inside_a_batch_names_its_source():
    good = RobotDataset([_ep()], horizon=2, name="good")
    bad = RobotDataset(
        [_ep(actions=np.zeros((5, 9), np.float32), where="bad-episode")], horizon=2, name="bad"
    )
    mix = Mixture(
        [
            Source(kind=Kind.ME, name="good", weight=1, dataset=good),
            Source(kind=Kind.CE, name="bad", weight=1, dataset=bad),
        ],
        batch_size=8,
        transform=PadTo(state_dim=4, action_dim=4, horizon=2),
    )
    with pytest.raises(
        DataError, match=r"source 'bad' \(CE\): bad-episode#t=\d: action dim 9 exceeds the model's 4"
    ):
        mix.batch(0)


def test_episode_format_round_trip(tmp_path):
    eps = [synthetic.episode(np.random.default_rng(i)) for i in range(3)]
    d = EpisodeDir(write_episodes(tmp_path, eps))
    assert len(d) == 3 and d.cameras == ("base_0_rgb", "left_wrist_0_rgb")
    back = d[1]
    np.testing.assert_array_equal(back.actions, eps[1].actions)
    np.testing.assert_array_equal(back.images["base_0_rgb"], eps[1].images["base_0_rgb"])
    assert back.subtasks == list(eps[1].subtasks) and back.prompt == eps[1].prompt


def test_episode_cache_is_safe_across_loader_threads():
    """The loader's worker threads share a source's episode cache; concurrent evictions must not race
    (two threads evicting the same oldest entry raised KeyError in a main-job run)."""
    import concurrent.futures as cf
    import sys

    ds = RobotDataset([_ep(where=f"ep-{i}") for i in range(16)], horizon=2, cache=2)
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible: makes a race show at once
    try:

        def hammer(seed):
            rng = np.random.default_rng(seed)
            return [ds.sample(rng)["where"] for _ in range(3000)]

        with cf.ThreadPoolExecutor(4) as pool:
            results = list(pool.map(hammer, range(4)))
    finally:
        sys.setswitchinterval(old)
    assert all(len(r) == 3000 for r in results)
    assert len(ds._cache) <= 2


class _Count:
    """A `Counted` that the transform counts into: examples seen per source."""

    def __init__(self):
        self.n: dict[str, int] = {}

    def __call__(self, ex, rng):
        self.n[ex["source"]] = self.n.get(ex["source"], 0) + 1
        return ex

    def counters(self):
        return dict(self.n)

    def absorb(self, delta):
        for k, v in delta.items():
            self.n[k] = self.n.get(k, 0) + v


def test_worker_processes_give_the_thread_loaders_batches_and_counts():
    """`Loader(processes=2)`: forked workers, the same batches as threads (batch(step) is pure), resumed
    at any step, and the transforms' counts come back from the workers."""
    srcs = synthetic.sources(horizon=4, episodes=2, kinds=("MM", "WD"))
    count = _Count()
    tf = Compose(
        [count, Cameras(["base_0_rgb", "left_wrist_0_rgb"], 16), PadTo(state_dim=6, action_dim=4, horizon=4)]
    )
    mix = Mixture(srcs, batch_size=4, seed=0, transform=tf)
    procs = Loader(mix, prefetch=2, processes=2, counted=[count])
    assert procs.prefetch == 4  # a batch per worker in flight, and one more each
    got = []
    for step, batch in procs.iterate(3):
        got.append((step, batch))
        if step == 8:
            break
    assert [s for s, _ in got] == list(range(3, 9))
    for s, b in got:
        ref = mix.batch(s)  # in this process: counts 4 more
        np.testing.assert_array_equal(b["actions"], ref["actions"])
        np.testing.assert_array_equal(b["images"]["base_0_rgb"], ref["images"]["base_0_rgb"])
    assert sum(procs.state()["counts"].values()) == 6 * 4
    # the workers computed the 6 consumed batches and up to 4 prefetched ones; this process the 6 refs
    seen = sum(count.n.values())
    assert 6 * 4 + 6 * 4 <= seen <= 6 * 4 + 10 * 4, count.n
    threads = Loader(mix, prefetch=2, workers=2)
    for step, _ in threads.iterate(3):
        if step == 8:
            break
    assert procs.state() == threads.state()  # the same tally of drawn sources
    with pytest.raises(ValueError, match="processes"):
        Loader(mix, processes=-1)


def test_a_workers_data_error_reaches_the_consumer_with_its_origin():
    bad = RobotDataset(
        [_ep(actions=np.zeros((5, 9), np.float32), where="bad-episode")], horizon=2, name="bad"
    )
    mix = Mixture(
        [Source(kind=Kind.CE, name="bad", weight=1, dataset=bad)],
        batch_size=2,
        transform=PadTo(state_dim=4, action_dim=4, horizon=2),
    )
    with pytest.raises(DataError, match=r"source 'bad' \(CE\): bad-episode#t=\d: action dim 9") as err:
        next(Loader(mix, processes=1).iterate(0))
    assert err.value.where.startswith("source 'bad'") and "action dim 9" in err.value.problem


def test_auto_processes_by_cores():
    from pi05.data.mixture import auto_processes

    assert [auto_processes(c) for c in (1, 2, 7, 8, 16, 64)] == [0, 0, 0, 4, 8, 8]
