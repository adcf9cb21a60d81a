"""Min-max normalization to [-1, 1], fitted from data and stored in the checkpoint."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_RANGE = 1e-4


@dataclass
class RangeNormalizer:
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def fit(cls, data: np.ndarray) -> "RangeNormalizer":
        d = np.asarray(data, np.float64).reshape(-1, np.shape(data)[-1])
        if len(d) == 0:
            raise ValueError("cannot fit a normalizer on no data")
        if not np.isfinite(d).all():
            raise ValueError("cannot fit a normalizer on NaN or inf")
        return cls(d.min(0).astype(np.float32), d.max(0).astype(np.float32))

    @property
    def _scale(self) -> np.ndarray:
        rng = self.hi - self.lo
        # constant dimensions map to 0 instead of blowing up
        return np.where(rng < MIN_RANGE, 1.0, 2.0 / np.maximum(rng, MIN_RANGE)).astype(np.float32)

    @property
    def _offset(self) -> np.ndarray:
        rng = self.hi - self.lo
        return np.where(rng < MIN_RANGE, -self.lo, -1.0 - self.lo * self._scale).astype(np.float32)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, np.float32) * self._scale + self._offset).astype(np.float32)

    def unnormalize(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, np.float32) - self._offset) / self._scale).astype(np.float32)

    def tensors(self, prefix: str) -> dict[str, np.ndarray]:
        return {f"{prefix}.lo": self.lo, f"{prefix}.hi": self.hi}

    @classmethod
    def from_tensors(cls, t: dict[str, np.ndarray], prefix: str) -> "RangeNormalizer":
        return cls(np.asarray(t[f"{prefix}.lo"], np.float32), np.asarray(t[f"{prefix}.hi"], np.float32))


@dataclass
class PolicyNormalizer:
    state: RangeNormalizer
    action: RangeNormalizer
    # a per-skill action space: the normalizer of the chunks that stay absolute (None: one space)
    absolute: RangeNormalizer | None = None

    @classmethod
    def fit(cls, states: np.ndarray, actions: np.ndarray) -> "PolicyNormalizer":
        return cls(RangeNormalizer.fit(states), RangeNormalizer.fit(actions))

    def normalize_chunks(self, chunks: np.ndarray, absolute: np.ndarray | None = None) -> np.ndarray:
        """(B, H, A) chunks normalized, those with ``absolute[b]`` by the absolute space's normalizer."""
        out = self.action.normalize(chunks)
        if self.absolute is not None and absolute is not None and np.any(absolute):
            sel = np.asarray(absolute, bool)
            out[sel] = self.absolute.normalize(np.asarray(chunks)[sel])
        return out

    def unnormalize_chunk(self, x: np.ndarray, absolute: bool = False) -> np.ndarray:
        return (self.absolute if absolute and self.absolute is not None else self.action).unnormalize(x)

    def tensors(self) -> dict[str, np.ndarray]:
        extra = self.absolute.tensors("normalizer.absolute") if self.absolute is not None else {}
        return {**self.state.tensors("normalizer.state"), **self.action.tensors("normalizer.action"), **extra}

    @classmethod
    def from_tensors(cls, t: dict[str, np.ndarray]) -> "PolicyNormalizer":
        absolute = RangeNormalizer.from_tensors(t, "normalizer.absolute") if "normalizer.absolute.lo" in t else None
        return cls(RangeNormalizer.from_tensors(t, "normalizer.state"), RangeNormalizer.from_tensors(t, "normalizer.action"),
                   absolute)
