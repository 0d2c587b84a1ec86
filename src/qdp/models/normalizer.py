"""Min-max normalisation to [-1, 1] per feature, kept outside the networks.

Statistics are computed from the training data, saved with every checkpoint (as plain lists in
its JSON) and applied by the policy before and after the network, as in Diffusion Policy.
"""

from __future__ import annotations

import numpy as np
import torch


class Normalizer:
    """``x -> 2 (x - lo) / (hi - lo) - 1`` per feature; features with ``hi - lo < eps`` are
    only centred (their range is treated as ``2``) so constants do not blow up."""

    def __init__(self, lo, hi, eps: float = 1e-4):
        self.lo = torch.as_tensor(np.asarray(lo, dtype=np.float32))
        self.hi = torch.as_tensor(np.asarray(hi, dtype=np.float32))
        if self.lo.shape != self.hi.shape:
            raise ValueError(f"lo {tuple(self.lo.shape)} and hi {tuple(self.hi.shape)} differ in shape")
        rng = self.hi - self.lo
        const = rng < eps
        self.scale = torch.where(const, torch.ones_like(rng), 2.0 / rng.clamp_min(eps))
        self.offset = torch.where(const, -(self.lo + self.hi) / 2, -self.lo * self.scale - 1.0)

    @classmethod
    def fit(cls, x: np.ndarray, margin: float = 0.0) -> "Normalizer":
        """Fit on ``(..., D)`` data; ``margin`` widens the range by that fraction each side."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, np.shape(x)[-1])
        lo, hi = x.min(0), x.max(0)
        pad = (hi - lo) * margin
        return cls(lo - pad, hi + pad)

    @property
    def dim(self) -> int:
        return int(self.lo.shape[-1])

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.dim:
            raise ValueError(f"expected features of size {self.dim} in the last axis, got shape {tuple(x.shape)}")

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        return x * self.scale.to(x) + self.offset.to(x)

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        self._check(y)
        return (y - self.offset.to(y)) / self.scale.to(y)

    def state_dict(self) -> dict:
        return {"lo": self.lo.tolist(), "hi": self.hi.tolist()}

    @classmethod
    def from_state_dict(cls, d: dict) -> "Normalizer":
        try:
            return cls(d["lo"], d["hi"])
        except (KeyError, TypeError) as e:
            raise ValueError(f"malformed normaliser statistics ({e}); expected {{'lo': [...], 'hi': [...]}}") from None
