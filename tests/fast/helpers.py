"""Shared by the FAST tests: the oracle, the reference algorithm, smooth chunks, fitted tokenizers."""

from pathlib import Path

import numpy as np
import pytest
import scipy.fft

from pi05 import fast

_REPO = Path(__file__).resolve().parents[2]
_CANDIDATES = [
    _REPO / "tests" / "data" / "fast_oracle",
    Path(__file__).resolve().parents[3] / "shared" / "oracle" / "fast",
]
ORACLE = next((p for p in _CANDIDATES if (p / "fast_cases.npz").is_file()), None)
needs_oracle = pytest.mark.skipif(ORACLE is None, reason=f"FAST oracle not found in {_CANDIDATES}")


def load_oracle():
    """The oracle's tokenizer (loaded by us), its cases and reference ids."""
    assert ORACLE is not None
    d = np.load(ORACLE / "fast_cases.npz")
    off = d["token_offsets"]
    ids = [d["token_ids_flat"][off[i] : off[i + 1]].tolist() for i in range(len(off) - 1)]
    return fast.load(ORACLE), d, ids


# The reference algorithm, straight from the oracle README: per chunk, scipy DCT, tokenizers BPE.
def ref_encode(bpe, chunk, scale, min_token):
    coeff = np.around(scipy.fft.dct(chunk, axis=0, norm="ortho") * scale)
    return bpe.encode("".join(map(chr, np.maximum(coeff.flatten() - min_token, 0).astype(int)))).ids


def ref_decode(bpe, ids, t, d, scale, min_token):
    try:
        coeff = (np.array(list(map(ord, bpe.decode(ids)))) + min_token).reshape(-1, d)
        assert coeff.shape == (t, d)
    except Exception:
        coeff = np.zeros((t, d))
    return scipy.fft.idct(coeff / scale, axis=0, norm="ortho")


def smooth_chunks(rng, n, t, d):
    s = np.linspace(0, 1, t)[None, :, None]
    f = rng.uniform(0.2, 1.5, (n, 1, d))
    x = rng.uniform(0.2, 0.9, (n, 1, d)) * np.sin(2 * np.pi * f * s + rng.uniform(0, 6.3, (n, 1, d)))
    return x + rng.normal(0, 0.01, x.shape)


def fit_small():
    """A tokenizer fitted on 400 smooth chunks of 10 x 3 (vocabulary 400)."""
    rng = np.random.default_rng(1)
    return fast.fit(smooth_chunks(rng, 400, 10, 3), vocab_size=400, scale=10)
