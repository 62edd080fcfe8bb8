"""Array helpers of the FAST piece cache against plain numpy (pi05/_fast_arrays.py)."""

import numpy as np
import pytest

from pi05._fast_arrays import unique_pairs


@pytest.mark.parametrize("seed", range(4))
def test_unique_pairs_is_exact(seed):
    """Against np.unique on keys with many duplicates, keys equal in one word only, and a zero key."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 5000))
    k1 = rng.integers(0, 40, n).astype(np.uint64) << np.uint64(int(rng.integers(0, 40)))
    k2 = rng.integers(0, 3, n).astype(np.uint64)
    k1[: n // 3] = 0
    rep, inv = unique_pairs(k1, k2)
    want = np.unique(np.stack([k1, k2], 1), axis=0)
    assert rep.size == len(want) and (np.diff(rep) > 0).all()
    assert (k1[rep[inv]] == k1).all() and (k2[rep[inv]] == k2).all()
    assert len(np.unique(np.stack([k1[rep], k2[rep]], 1), axis=0)) == rep.size


def test_unique_pairs_with_colliding_slots(monkeypatch):
    """Every key in the same first slot: the probing alone separates them."""
    import pi05._fast_arrays as arrays

    monkeypatch.setattr(arrays, "_M1", np.uint64(0))
    monkeypatch.setattr(arrays, "_M2", np.uint64(0))
    k1 = np.array([5, 7, 5, 9, 7, 5], np.uint64)
    k2 = np.array([1, 1, 1, 1, 2, 1], np.uint64)
    rep, inv = arrays.unique_pairs(k1, k2)
    assert rep.size == 4
    assert (k1[rep[inv]] == k1).all() and (k2[rep[inv]] == k2).all()


def test_unique_pairs_empty():
    rep, inv = unique_pairs(np.zeros(0, np.uint64), np.zeros(0, np.uint64))
    assert rep.size == 0 and inv.size == 0
