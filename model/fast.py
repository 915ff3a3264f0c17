"""FAST action tokenizer: DCT over time, scale and round, flatten, BPE.

Encode a (horizon, dim) chunk of *normalised* actions:

1. DCT-II (orthonormal) along the time axis, per action dimension;
2. ``round(coefficient * scale)`` and clamp to the range seen when fitting;
3. flatten time-major (all dimensions of the lowest frequency first), so a
   truncated sequence loses the highest frequencies first;
4. map each integer to one private-use Unicode character and BPE the string.

Decode inverts each step. A token sequence that does not decode to exactly
``horizon * dim`` integers (a model can emit anything) is padded with zero
coefficients or truncated, and reported as ``ok=False``: the chunk is always the
right shape and never silently zero.

Quantisation bound: each coefficient is off by at most ``0.5 / scale`` and the
inverse DCT is orthonormal, so every decoded value is within
``sqrt(horizon) * 0.5 / scale`` of the input (values inside the fitted range).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.fft import dct, idct
from tokenizers import Tokenizer, models, trainers

CHAR_OFFSET = 0xE000  # Unicode private-use area: no whitespace or control characters


@dataclass(frozen=True)
class DecodeResult:
    chunk: np.ndarray  # (horizon, dim) float32, always this shape
    ok: bool  # False: the tokens were malformed and the chunk was repaired
    problem: str = ""  # what was wrong, empty when ok


class FastTokenizer:
    """Fit on action chunks, then ``encode`` chunk -> BPE ids and ``decode`` ids -> chunk."""

    def __init__(
        self, horizon: int, dim: int, scale: float, min_value: int, max_value: int, bpe: Tokenizer
    ) -> None:
        self.horizon = horizon
        self.dim = dim
        self.scale = scale
        self.min_value = min_value
        self.max_value = max_value
        self._bpe = bpe
        self._vocab_strings = [bpe.id_to_token(i) for i in range(bpe.get_vocab_size())]

    # --- fitting -------------------------------------------------------------

    @classmethod
    def fit(
        cls, chunks: np.ndarray, scale: float = 10.0, vocab_size: int = 1024, min_frequency: int = 2
    ) -> FastTokenizer:
        """Fit the integer range and BPE merges on (N, horizon, dim) normalised chunks."""
        if chunks.ndim != 3 or len(chunks) == 0:
            raise ValueError(f"fit needs (N, horizon, dim) chunks, got {chunks.shape}")
        _, horizon, dim = chunks.shape
        coefficients = np.rint(dct(chunks, type=2, norm="ortho", axis=1) * scale).astype(np.int64)
        min_value, max_value = int(coefficients.min()), int(coefficients.max())
        alphabet = [chr(CHAR_OFFSET + v) for v in range(max_value - min_value + 1)]
        if vocab_size < len(alphabet):
            raise ValueError(
                f"vocab_size {vocab_size} is smaller than the {len(alphabet)} "
                f"integer values seen; raise vocab_size or lower scale"
            )
        bpe = Tokenizer(models.BPE())
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size,
            min_frequency=min_frequency,
            initial_alphabet=alphabet,
            show_progress=False,
            special_tokens=[],
            limit_alphabet=len(alphabet),
        )
        strings = (_to_string(_flatten(c), min_value) for c in coefficients)
        bpe.train_from_iterator(strings, trainer=trainer, length=len(coefficients))
        return cls(horizon, dim, scale, min_value, max_value, bpe)

    @property
    def vocab_size(self) -> int:
        return len(self._vocab_strings)

    # --- encode / decode -----------------------------------------------------

    def integers(self, chunk: np.ndarray) -> np.ndarray:
        """(horizon, dim) -> flattened, clamped integer DCT coefficients (horizon*dim,)."""
        if chunk.shape != (self.horizon, self.dim):
            raise ValueError(f"expected a ({self.horizon}, {self.dim}) chunk, got {chunk.shape}")
        coefficients = np.rint(
            dct(np.asarray(chunk, dtype=np.float64), type=2, norm="ortho", axis=0) * self.scale
        )
        clamped = np.clip(coefficients, self.min_value, self.max_value).astype(np.int64)
        return _flatten(clamped)

    def encode(self, chunk: np.ndarray) -> list[int]:
        return self._bpe.encode(_to_string(self.integers(chunk), self.min_value)).ids

    def decode(self, ids: list[int] | np.ndarray) -> DecodeResult:
        problems = []
        pieces = []
        for token in (int(t) for t in ids):
            if 0 <= token < self.vocab_size:
                pieces.append(self._vocab_strings[token])
            else:
                problems.append(
                    f"token id {token} outside the vocabulary (0..{self.vocab_size - 1})"
                )
        text = "".join(pieces)
        values = np.array([ord(c) - CHAR_OFFSET + self.min_value for c in text], dtype=np.int64)
        wanted = self.horizon * self.dim
        if len(values) != wanted:
            problems.append(
                f"tokens decode to {len(values)} coefficients, expected {wanted}; "
                "padded the missing high frequencies with 0 / truncated"
            )
            values = np.concatenate([values, np.zeros(max(0, wanted - len(values)), np.int64)])
            values = values[:wanted]
        coefficients = values.reshape(self.horizon, self.dim) / self.scale
        chunk = idct(coefficients, type=2, norm="ortho", axis=0).astype(np.float32)
        return DecodeResult(chunk, not problems, "; ".join(problems))

    def token_lengths(self) -> np.ndarray:
        """(vocab_size,) how many coefficients each token id stands for."""
        return np.array([len(v) for v in self._vocab_strings], dtype=np.int64)

    def ids_to_integers(self, ids: list[int]) -> np.ndarray:
        """The flattened integer coefficients a valid token sequence stands for."""
        text = "".join(self._vocab_strings[int(t)] for t in ids)
        return np.array([ord(c) - CHAR_OFFSET + self.min_value for c in text], dtype=np.int64)

    def next_token_table(self, integers: np.ndarray) -> np.ndarray:
        """Entry k: the first token of the BPE of ``integers[k:]``, for k < len; -1 at the end.

        Following the table from k = 0 (k += length of the token taken) spells ``integers``
        whatever was taken before, which is how RICL's interpolation layer stays aligned with
        a neighbour by coefficient when the decoded prefix tokenised differently."""
        text = _to_string(np.asarray(integers), self.min_value)
        suffixes = [text[k:] for k in range(len(text))]
        firsts = [e.ids[0] for e in self._bpe.encode_batch(suffixes)] if suffixes else []
        return np.array([*firsts, -1], dtype=np.int64)

    def error_bound(self) -> float:
        """Largest decode error per value for chunks whose coefficients are in range."""
        return math.sqrt(self.horizon) * 0.5 / self.scale

    # --- persistence ---------------------------------------------------------

    def save(self, directory: str | Path) -> None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self._bpe.save(str(directory / "bpe.json"))
        params = FastParams(self.horizon, self.dim, self.scale, self.min_value, self.max_value)
        (directory / "fast.json").write_text(json.dumps(asdict(params), indent=2))

    @classmethod
    def load(cls, directory: str | Path) -> FastTokenizer:
        directory = Path(directory)
        params = FastParams(**json.loads((directory / "fast.json").read_text()))
        bpe = Tokenizer.from_file(str(directory / "bpe.json"))
        return cls(
            params.horizon, params.dim, params.scale, params.min_value, params.max_value, bpe
        )


@dataclass(frozen=True)
class FastParams:
    horizon: int
    dim: int
    scale: float
    min_value: int
    max_value: int


def _flatten(coefficients: np.ndarray) -> np.ndarray:
    """(..., horizon, dim) -> (..., horizon*dim), time-major: frequency 0 of every dim first."""
    return coefficients.reshape(*coefficients.shape[:-2], -1)


def _to_string(values: np.ndarray, min_value: int) -> str:
    return "".join(chr(CHAR_OFFSET + int(v) - min_value) for v in values)
