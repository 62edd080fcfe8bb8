"""Word cuts at whitespace and apostrophes in the FAST piece cache (pi05/_fast_bpe.py `_class_tables`,
pi05/_fast_pieces.py `_piece_kinds`): pieces that are one pre-tokenizer word go to the model without
pre-tokenizer, and the ids stay those of `tokenizers` on the whole string."""

import numpy as np
import pytest
import tokenizers
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pi05._fast_bpe import CachedBpe

_ZERO = ord("5")
# Whitespace (the space, a tab, a carriage return), apostrophes before digits and letters (contractions
# 'd, 'm, 'll), letters and other symbols, around the zero '5' (a digit, as in fitted FAST tokenizers).
_PARTS = [
    " 5",
    " 55",
    "\t5",
    "\r55",
    "  5",
    " \t5",
    "'5",
    "'55",
    "'d",
    "'ll",
    "'m",
    "('5",
    "% 5",
    "a 5",
    "5 ",
    "5\t",
    "d'5",
    "'",
    " ",
    "\t",
    "5'",
    "ad",
    "%(",
    "12",
    "378",
    "5" * 6,
    "5" * 3,
]


def _text(codes) -> str:
    return np.asarray(codes, "<u4").tobytes().decode("utf-32-le")


@pytest.fixture(scope="module")
def ws_bpe():
    """A byte-level BPE fitted, as `fast.fit` fits one, on strings rich in the parts above, so that
    merges join a space, a tab or an apostrophe with the digits after them."""
    rng = np.random.default_rng(0)
    corpus = ["".join(rng.choice(_PARTS, 30)) for _ in range(400)]
    bpe = tokenizers.Tokenizer(tokenizers.models.BPE())
    bpe.pre_tokenizer = tokenizers.pre_tokenizers.ByteLevel(add_prefix_space=False, trim_offsets=True)
    trainer = tokenizers.trainers.BpeTrainer(
        vocab_size=400,
        min_frequency=2,
        show_progress=False,
        special_tokens=[],
        initial_alphabet=[chr(i) for i in range(128)],
        max_token_length=10000,
    )
    bpe.train_from_iterator(corpus, trainer=trainer)
    return bpe


def _rows(seed: int, n_rows: int = 6, length: int = 120) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(n_rows):
        row: list[int] = []
        while len(row) < length:
            row += [ord(c) for c in rng.choice(_PARTS)]
        rows.append(row[:length])
    return np.array(rows, np.int64)


def _plain(bpe, rows):
    return [bpe.encode(_text(r)).ids for r in rows]


def test_vocabulary_merges_across_whitespace_and_apostrophes(ws_bpe):
    """The fixture is a real test: its vocabulary joins a space with the digits after it and an
    apostrophe with letters (a wrong cut or a wrong word there changes ids). A tab or an apostrophe
    before a digit is a word boundary of the pre-tokenizer, so no token holds those pairs."""
    vocab = ws_bpe.get_vocab()
    assert "Ġ5" in vocab and "'d" in vocab and "'ll" in vocab
    assert not any(t.startswith(("ĉ5", "'5", "č5")) for t in vocab)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1))
def test_cuts_at_whitespace_and_apostrophes_are_exact(ws_bpe, seed):
    cache = CachedBpe(ws_bpe, zero=_ZERO, max_code=127)
    assert cache.reason is None
    rows = _rows(seed)
    assert cache.encode(rows) == _plain(ws_bpe, rows)  # cold
    assert cache.encode(rows[::-1]) == _plain(ws_bpe, rows[::-1])  # warm


def test_one_word_pieces_skip_the_pre_tokenizer(ws_bpe, monkeypatch):
    """Pieces with a leading space or an apostrophe before a digit go to the model without
    pre-tokenizer (few whole strings go to `tokenizers`), and the rules matter: treating every
    piece as one word, or cutting after whitespace too, gives other ids on these rows."""
    rows = _rows(1, n_rows=20)
    want = _plain(ws_bpe, rows)
    cache = CachedBpe(ws_bpe, zero=_ZERO, max_code=127)
    strings = []
    encode_strings = cache._encode_strings
    monkeypatch.setattr(cache, "_encode_strings", lambda s: strings.extend(s) or encode_strings(s))
    assert cache.encode(rows) == want
    assert sum(map(len, strings)) < rows.size // 4
    monkeypatch.undo()

    wrong = CachedBpe(ws_bpe, zero=_ZERO, max_code=127)
    monkeypatch.setattr(
        wrong, "_piece_kinds", lambda codes, piece, s, ln: (np.zeros(s.size, bool), np.zeros(s.size, bool))
    )
    assert wrong.encode(rows) != want
    monkeypatch.undo()

    wrong = CachedBpe(ws_bpe, zero=_ZERO, max_code=127)
    c5, cut = wrong._class_tables()
    cut = cut.reshape(5, 5).copy()
    cut[0, 1:] = True  # also after whitespace: the lookahead of the whitespace words crosses it
    monkeypatch.setattr(wrong, "_class_tables", lambda: (c5, cut.reshape(-1)))
    assert wrong.encode(rows) != want
