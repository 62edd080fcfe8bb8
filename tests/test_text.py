"""SentencePiece wrapper and the shipped small tokenizer."""

import importlib.util
from pathlib import Path

import pytest
from spm_helpers import train_sentencepiece

from pi05 import text

_REPO = Path(__file__).resolve().parents[1]


def train_tiny(tmp_path: Path, user_symbols=()) -> Path:
    """A tiny SentencePiece model with PaliGemma's special ids, trained from scratch."""
    words = [
        "pick",
        "place",
        "open",
        "close",
        "the",
        "red",
        "blue",
        "green",
        "cup",
        "bowl",
        "drawer",
        "into",
        "onto",
        "Task",
        "State",
        "Action",
    ]
    lines = "\n".join(" ".join(words[i:] + words[:i]) for i in range(len(words))) + "\n"
    return train_sentencepiece(
        tmp_path, lines, name="tiny", vocab_size=60, user_symbols=user_symbols, character_coverage=1.0
    )


def test_load_trained_model(tmp_path):
    tok = text.TextTokenizer.from_file(train_tiny(tmp_path))
    assert (tok.pad_id, tok.eos_id, tok.bos_id, tok.unk_id) == (0, 1, 2, 3)
    ids = tok.encode("pick the red cup", add_bos=True, add_eos=True)
    assert ids[0] == 2 and ids[-1] == 1 and 3 not in ids
    assert tok.decode(ids[1:-1]) == "pick the red cup"
    with pytest.raises(ValueError, match="outside the text vocabulary"):
        tok.decode([5, tok.vocab_size])
    assert tok.piece_to_id("<definitely-not-a-piece>") is None
    assert tok.piece_to_id("<unk>") == 3


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        text.TextTokenizer.from_file(tmp_path / "nope.model")


def test_shipped_tokenizer():
    tok = text.default()
    assert tok.vocab_size == 512
    assert (tok.pad_id, tok.eos_id, tok.bos_id, tok.unk_id) == (0, 1, 2, 3)
    cm = tok.piece_to_id("<control_mode>")
    assert cm is not None and tok.encode("<control_mode>") == [cm]
    assert tok.encode("\n") == [tok.piece_to_id("\n")]
    s = "Task: Pick up the red cup, <control_mode> end effector <control_mode>, State: 0 17 255;\nAction: |"
    ids = tok.encode(s)
    assert tok.unk_id not in ids and tok.decode(ids) == s
    # digits are split like Gemma's tokenizer
    assert len(tok.encode("255")) == 3


def test_shipped_tokenizer_rebuilds_identically(tmp_path):
    spec = importlib.util.spec_from_file_location(
        "make_text_tokenizer", _REPO / "scripts" / "make_text_tokenizer.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    corpus, model = mod.build(tmp_path)
    assert model.read_bytes() == text.DEFAULT_MODEL.read_bytes()
    assert corpus.read_bytes() == (text.DEFAULT_MODEL.parent / "text_corpus.txt").read_bytes()


def test_encode_memo_equals_sentencepiece_and_is_not_aliased():
    tok = text.TextTokenizer.from_file(text.DEFAULT_MODEL)
    tok.memo_size = 3
    words = ["pick up the red cup", "|", "open the drawer", "Task: put", "pick up the red cup", "0 12 255"]
    for _ in range(2):
        for w in words:
            assert tok.encode(w) == list(tok.sp.encode(w))
            assert tok.encode(w, add_bos=True, add_eos=True) == [tok.bos_id, *tok.sp.encode(w), tok.eos_id]
    assert len(tok._memo) == 3  # capped: later strings are encoded, not stored
    ids = tok.encode("|")
    ids.append(-1)
    assert tok.encode("|") == list(tok.sp.encode("|"))
    assert (tok.pad_id, tok.bos_id, tok.eos_id, tok.unk_id) == (
        max(tok.sp.pad_id(), 0),
        tok.sp.bos_id(),
        tok.sp.eos_id(),
        tok.sp.unk_id(),
    )
    with pytest.raises(TypeError, match="str"):
        tok.encode(["a", "b"])
