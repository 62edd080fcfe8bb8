"""Text tokenizer: a thin SentencePiece wrapper for PaliGemma `.model` files and the shipped small model.

PaliGemma's tokenizer (`paligemma_tokenizer.model`, 257 152 pieces: Gemma's 256 000, then 1024
`<locNNNN>` and 128 `<segNNN>`) loads with `TextTokenizer.from_file`; nothing is downloaded here.

`default()` loads the small tokenizer shipped in `pi05/assets/text_tokenizer.model` (512 pieces), built by
`scripts/make_text_tokenizer.py` from the robot-task corpus `pi05/assets/text_corpus.txt`. It keeps
PaliGemma's special ids (pad 0, eos 1, bos 2, unk 3), splits digits like Gemma, keeps whitespace
verbatim (identity normalisation, so "\\n" is a piece as in PaliGemma) and has `<control_mode>` as one
piece. It has no `<locNNNN>` pieces: the prompt layout (`pi05.prompt`) maps location bins to a
reserved id range instead, so a 1024-token model can hold text, locations and FAST ids at once.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import sentencepiece

__all__ = ["DEFAULT_MODEL", "TextTokenizer", "default"]

DEFAULT_MODEL = Path(__file__).resolve().parent / "assets" / "text_tokenizer.model"


class TextTokenizer:
    """SentencePiece tokenizer with PaliGemma's conventions (BOS / EOS added on request)."""

    # Loaders encode the same prompts, subtasks and separators for every example: up to this many
    # distinct strings keep their ids (a dict lookup instead of a SentencePiece call).
    memo_size = 100_000

    def __init__(self, processor: sentencepiece.SentencePieceProcessor):
        self.sp = p = processor
        # fixed for a processor; read once (each SentencePiece call costs ~50 µs from Python)
        self._special = (max(p.pad_id(), 0), p.bos_id(), p.eos_id(), p.unk_id())
        self._memo: dict[str, tuple[int, ...]] = {}

    @classmethod
    def from_file(cls, path: str | Path) -> TextTokenizer:
        """Load a SentencePiece `.model` file (PaliGemma's, the shipped one, or your own)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"SentencePiece model not found: {path}")
        return cls.from_bytes(path.read_bytes())

    @classmethod
    def from_bytes(cls, model_proto: bytes) -> TextTokenizer:
        """Load a serialised SentencePiece model."""
        return cls(sentencepiece.SentencePieceProcessor(model_proto=model_proto))

    @property
    def vocab_size(self) -> int:
        return self.sp.vocab_size()

    @property
    def pad_id(self) -> int:
        # PaliGemma pads with 0; models trained without a pad piece report -1, and 0 is what openpi uses.
        return self._special[0]

    @property
    def bos_id(self) -> int:
        return self._special[1]

    @property
    def eos_id(self) -> int:
        return self._special[2]

    @property
    def unk_id(self) -> int:
        return self._special[3]

    def encode(self, text: str, *, add_bos: bool = False, add_eos: bool = False) -> list[int]:
        """Token ids of `text`, with BOS / EOS if asked (and if the model has them)."""
        if not isinstance(text, str):
            raise TypeError(f"encode: text must be a str, got {type(text).__name__}")
        memo = self._memo.get(text)
        if memo is None:
            memo = tuple(self.sp.encode(text))
            if len(self._memo) < self.memo_size:
                self._memo[text] = memo
        ids = list(memo)
        if add_bos:
            if self.bos_id < 0:
                raise ValueError("encode(add_bos=True): this SentencePiece model has no BOS piece")
            ids = [self.bos_id, *ids]
        if add_eos:
            if self.eos_id < 0:
                raise ValueError("encode(add_eos=True): this SentencePiece model has no EOS piece")
            ids = [*ids, self.eos_id]
        return ids

    def decode(self, ids: Sequence[int]) -> str:
        """Text of `ids`; ids outside the vocabulary raise ValueError (never silently skipped)."""
        ids = [int(i) for i in ids]
        bad = [i for i in ids if not 0 <= i < self.vocab_size]
        if bad:
            raise ValueError(f"decode: ids {bad[:8]} are outside the text vocabulary [0, {self.vocab_size})")
        return self.sp.decode(ids)

    def piece_to_id(self, piece: str) -> int | None:
        """Id of an exact piece, or None when the model does not have it."""
        i = self.sp.piece_to_id(piece)
        return None if i == self.unk_id and piece != self.sp.id_to_piece(self.unk_id) else i

    def id_to_piece(self, i: int) -> str:
        return self.sp.id_to_piece(int(i))

    def __repr__(self) -> str:
        return f"TextTokenizer(vocab_size={self.vocab_size}, bos={self.bos_id}, eos={self.eos_id})"


@functools.lru_cache(maxsize=1)
def default() -> TextTokenizer:
    """The small tokenizer shipped with the package (see the module docstring)."""
    if not DEFAULT_MODEL.is_file():
        raise FileNotFoundError(
            f"{DEFAULT_MODEL} is missing; rebuild it with `python scripts/make_text_tokenizer.py`"
        )
    return TextTokenizer.from_file(DEFAULT_MODEL)
