"""Quantile normalisation (q01/q99 -> [-1, 1]) for state and actions, as RICL/openpi do."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

MIN_SPAN = 1e-6  # a dimension that never moves (q01 == q99) maps to 0 instead of dividing by 0


@dataclass(frozen=True)
class QuantileStats:
    q01: list[float]
    q99: list[float]

    @classmethod
    def fit(cls, values: np.ndarray) -> QuantileStats:
        """Per-dimension 1st and 99th percentiles of (N, dim) values."""
        values = np.asarray(values, dtype=np.float64).reshape(-1, np.shape(values)[-1])
        q01, q99 = np.quantile(values, [0.01, 0.99], axis=0)
        return cls(q01.tolist(), q99.tolist())

    def normalize(self, values: np.ndarray) -> np.ndarray:
        low, high = np.asarray(self.q01), np.asarray(self.q99)
        span = np.maximum(high - low, MIN_SPAN)
        scaled = 2.0 * (np.asarray(values, dtype=np.float64) - low) / span - 1.0
        scaled = np.where(high - low < MIN_SPAN, 0.0, scaled)
        return np.clip(scaled, -1.0, 1.0).astype(np.float32)

    def unnormalize(self, values: np.ndarray) -> np.ndarray:
        low, high = np.asarray(self.q01), np.asarray(self.q99)
        span = np.where(high - low < MIN_SPAN, 0.0, high - low)
        return ((np.asarray(values, dtype=np.float64) + 1.0) / 2.0 * span + low).astype(np.float32)


@dataclass(frozen=True)
class NormStats:
    state: QuantileStats
    actions: QuantileStats

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(asdict(self), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> NormStats:
        raw = json.loads(Path(path).read_text())
        return cls(QuantileStats(**raw["state"]), QuantileStats(**raw["actions"]))
