"""`EpisodeCache` / `CachedEpisodes`: a run's sources share loaded episodes, exactly, within a byte budget."""

import concurrent.futures as cf

import numpy as np
import pytest

from pi05.data import EpisodeDir, RobotDataset, synthetic, write_episodes
from pi05.data.episodes import CachedEpisodes, EpisodeCache


class Counting:
    """A sequence of episodes that counts its loads."""

    def __init__(self, eps):
        self.eps, self.loads = eps, 0
        self.lengths = np.asarray([e.length for e in eps])

    def __len__(self):
        return len(self.eps)

    def __getitem__(self, i):
        self.loads += 1
        return self.eps[i]


def _eps(n, seed=0):
    return [synthetic.episode(np.random.default_rng(seed + i)) for i in range(n)]


def test_sources_of_one_folder_share_its_episodes_across_stages(tmp_path):
    d = write_episodes(tmp_path / "ME-x", _eps(6))
    cache = EpisodeCache()
    a, b = CachedEpisodes(EpisodeDir(d), cache), CachedEpisodes(EpisodeDir(d), cache)  # robot and HL
    for i in range(6):
        assert a[i] is b[i]  # one load, one object
    assert cache.stats()["misses"] == 6 and cache.stats()["hits"] == 6
    later = CachedEpisodes(EpisodeDir(tmp_path / "ME-x"), cache)  # a later stage's new objects
    assert later[5] is a[5] and cache.stats()["misses"] == 6
    plain = EpisodeDir(d)
    for i in range(6):
        np.testing.assert_array_equal(a[i].actions, plain[i].actions)
        np.testing.assert_array_equal(a[i].images["base_0_rgb"], plain[i].images["base_0_rgb"])
    assert a[-1] is a[5]
    with pytest.raises(IndexError, match="out of range"):
        a[6]


def test_folders_and_sequences_do_not_mix(tmp_path):
    cache = EpisodeCache()
    x = CachedEpisodes(EpisodeDir(write_episodes(tmp_path / "x", _eps(2, 0))), cache)
    y = CachedEpisodes(EpisodeDir(write_episodes(tmp_path / "y", _eps(2, 10))), cache)
    s = CachedEpisodes(Counting(_eps(2, 20)), cache)
    for i in range(2):
        assert not np.array_equal(x[i].actions, y[i].actions)
        assert not np.array_equal(x[i].actions, s[i].actions)
    assert cache.stats()["episodes"] == 6


def test_budget_stops_keeping_not_loading():
    eps = _eps(5)
    one = sum(a.nbytes for a in eps[0].images.values()) + eps[0].state.nbytes + eps[0].actions.nbytes
    src = Counting(eps)
    cache = EpisodeCache(max_bytes=int(2.5 * one))
    c = CachedEpisodes(src, cache)
    for _ in range(2):
        for i in range(5):
            np.testing.assert_array_equal(c[i].actions, eps[i].actions)
    st = cache.stats()
    assert 1 <= st["episodes"] <= 2 and st["bytes"] <= 2.5 * one
    assert src.loads == 10 - st["episodes"]  # kept ones are read once, the rest every time
    with pytest.raises(ValueError, match="max_bytes"):
        EpisodeCache(max_bytes=-1)


def test_robot_dataset_through_the_cache_draws_the_same_frames_from_threads():
    eps = _eps(8)
    ref = RobotDataset(eps, horizon=3)
    src = Counting(eps)
    cached = RobotDataset(CachedEpisodes(src, EpisodeCache()), horizon=3, cache=8)
    n = len(ref)
    assert len(cached) == n

    def draw(seed):
        rng = np.random.default_rng(seed)
        idx = rng.integers(n, size=400)
        return [(int(i), cached.get(int(i))) for i in idx]

    with cf.ThreadPoolExecutor(4) as pool:
        got = [x for r in pool.map(draw, range(4)) for x in r]
    for i, ex in got[:200]:
        want = ref.get(i)
        np.testing.assert_array_equal(ex["actions"], want["actions"])
        np.testing.assert_array_equal(ex["state"], want["state"])
    assert src.loads <= 8 * 4  # each episode read once (at most once per thread racing on it)
