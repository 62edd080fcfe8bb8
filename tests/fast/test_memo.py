"""`pi05.fast_memo.MemoFast`: the loader's memo gives exactly the tokenizer's ids and errors."""

import threading

import numpy as np
import pytest

from pi05.fast import FastEncodeError
from pi05.fast_memo import MemoFast

from .helpers import smooth_chunks as _smooth


def smooth_chunks(rng, n, t, d):  # well inside the range the fixture was fitted on
    return 0.5 * _smooth(rng, n, t, d)


def test_memo_ids_equal_the_tokenizer_and_repeats_hit(fitted):
    rng = np.random.default_rng(3)
    base = smooth_chunks(rng, 40, 10, 3)
    memo = MemoFast(fitted)
    want = fitted.encode(base)
    assert memo.encode(base) == want
    assert memo.stats() == {"hits": 0, "misses": 40, "entries": 40}
    # one chunk at a time, shuffled, plus a batch mixing seen and unseen rows
    for i in rng.permutation(40):
        assert memo.encode(base[i : i + 1]) == [want[i]]
    new = smooth_chunks(rng, 5, 10, 3)
    mixed = np.concatenate([new[:2], base[:3], new[2:]])
    assert memo.encode(mixed) == fitted.encode(mixed)
    assert memo.stats() == {"hits": 43, "misses": 45, "entries": 45}


def test_memo_keys_on_dtype_shape_and_every_value(fitted):
    rng = np.random.default_rng(4)
    x = smooth_chunks(rng, 1, 10, 3)
    memo = MemoFast(fitted)
    memo.encode(x)
    y = x.copy()
    y[0, 9, 2] += 0.3  # one value in the last row: a different chunk
    assert memo.encode(y) == fitted.encode(y)
    assert memo.encode(x.astype(np.float32)) == fitted.encode(x.astype(np.float32))
    assert memo.encode(x[:, :5]) == fitted.encode(x[:, :5])
    assert memo.stats()["misses"] == 4


def test_returned_lists_do_not_alias_the_memo(fitted):
    x = smooth_chunks(np.random.default_rng(5), 1, 10, 3)
    memo = MemoFast(fitted)
    first = memo.encode(x)[0]
    first.append(-1)
    assert memo.encode(x)[0] == fitted.encode(x)[0]


def test_errors_and_modes_are_the_tokenizers(fitted):
    big = np.full((1, 10, 3), 50.0)  # far outside the fitted range
    memo = MemoFast(fitted)
    with pytest.raises(FastEncodeError):
        memo.encode(big)
    clipped = memo.encode(big, on_unrepresentable="clip")
    assert clipped == fitted.encode(big, on_unrepresentable="clip")
    with pytest.raises(FastEncodeError):  # a clipped entry must not answer a "raise" call
        memo.encode(big)
    with pytest.raises((ValueError, TypeError)):  # wrong rank: jaxtyping's or the tokenizer's error
        memo.encode(np.zeros((10, 3)))


def test_full_memo_encodes_without_storing(fitted):
    x = smooth_chunks(np.random.default_rng(6), 6, 10, 3)
    memo = MemoFast(fitted, max_entries=2)
    assert memo.encode(x) == fitted.encode(x)
    assert memo.stats()["entries"] == 2
    assert memo.encode(x) == fitted.encode(x)
    with pytest.raises(ValueError, match="max_entries"):
        MemoFast(fitted, max_entries=-1)
    with pytest.raises(TypeError):  # beartype or our own check
        MemoFast(memo)


def test_delegates_the_rest_of_the_tokenizer(fitted):
    x = smooth_chunks(np.random.default_rng(7), 3, 10, 3)
    memo = MemoFast(fitted)
    ids = memo.encode(x)
    got, ok = memo.decode(ids, time_horizon=10, action_dim=3)
    want, want_ok = fitted.decode(ids, time_horizon=10, action_dim=3)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(ok, want_ok)
    assert memo.config == fitted.config


def test_threads_share_one_memo(fitted):
    x = smooth_chunks(np.random.default_rng(8), 30, 10, 3)
    want = fitted.encode(x)
    memo = MemoFast(fitted)
    errors = []

    def work(order):
        for i in order:
            if memo.encode(x[i : i + 1]) != [want[i]]:
                errors.append(i)

    rng = np.random.default_rng(9)
    threads = [threading.Thread(target=work, args=(rng.permutation(30),)) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert memo.stats()["entries"] == 30
