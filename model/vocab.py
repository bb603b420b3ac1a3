"""Word-level tokenizer for the command sentences: vocabulary built from the train split."""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

from core.errors import InputError
from core.files import write_text

PAD = "<pad>"
UNK = "<unk>"
PAD_ID = 0
UNK_ID = 1


class Tokenizer:
    """Lower-cased, space-split words -> ids; <pad> is 0, every unknown word maps to <unk> (1)."""

    def __init__(self, words: Iterable[str] = ()):
        self.itos: list[str] = [PAD, UNK]
        self.stoi: dict[str, int] = {PAD: PAD_ID, UNK: UNK_ID}
        for w in words:
            if w in self.stoi:
                raise ValueError(f"duplicate or reserved word in vocabulary: {w!r}")
            self.stoi[w] = len(self.itos)
            self.itos.append(w)

    @staticmethod
    def split(sentence: str) -> list[str]:
        """The words of a sentence: lower-cased, split on whitespace."""
        return sentence.lower().split()

    @classmethod
    def build(cls, sentences: Iterable[str], min_count: int = 1) -> Tokenizer:
        """A vocabulary of the words occurring >= min_count times, most frequent first (ties by word)."""
        counts: Counter[str] = Counter()
        for s in sentences:
            counts.update(cls.split(s))
        words = sorted(
            (w for w, c in counts.items() if c >= min_count and w not in (PAD, UNK)), key=lambda w: (-counts[w], w)
        )
        return cls(words)

    def encode(self, sentence: str) -> list[int]:
        """Token ids of a sentence (unknown words -> UNK_ID); no padding."""
        return [self.stoi.get(w, UNK_ID) for w in self.split(sentence)]

    def decode(self, ids: Iterable[int]) -> str:
        """The words of `ids` joined by spaces, padding ids dropped."""
        out = []
        for i in ids:
            i = int(i)
            if i == PAD_ID:
                continue
            if not 0 <= i < len(self.itos):
                raise ValueError(f"token id {i} outside the vocabulary (size {len(self.itos)})")
            out.append(self.itos[i])
        return " ".join(out)

    def __len__(self) -> int:
        return len(self.itos)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Tokenizer) and self.itos == other.itos

    def __repr__(self) -> str:
        return f"Tokenizer({len(self)} words)"

    def save(self, path: str | os.PathLike) -> None:
        """Write the vocabulary as JSON (atomic)."""
        write_text(path, json.dumps({"pad": PAD, "unk": UNK, "itos": self.itos}, indent=1) + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike) -> Tokenizer:
        """Read a vocabulary written by save()."""
        path = Path(path)
        try:
            obj = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(path, "vocabulary", f"cannot read JSON: {e}") from e
        itos = obj.get("itos") if isinstance(obj, dict) else None
        if not isinstance(itos, list) or itos[:2] != [PAD, UNK] or not all(isinstance(w, str) for w in itos):
            raise InputError(path, "itos", f"expected a list of words starting with {PAD!r}, {UNK!r}")
        if len(set(itos)) != len(itos):
            raise InputError(path, "itos", "duplicate words")
        return cls(itos[2:])
