"""Exponential moving average of model weights with Diffusion Policy's warm-up schedule."""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    """Keeps an averaged copy of a model.

    The decay after ``step`` optimisation steps is ``1 - (1 + step / inv_gamma) ** -power``,
    clamped to ``[min_value, max_value]`` (Diffusion Policy: power 0.75, max 0.9999), so early
    weights are forgotten quickly and late ones averaged over thousands of steps.
    """

    def __init__(self, model: nn.Module, power: float = 0.75, inv_gamma: float = 1.0,
                 min_value: float = 0.0, max_value: float = 0.9999):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.inv_gamma = power, inv_gamma
        self.min_value, self.max_value = min_value, max_value
        self.step = 0

    def decay(self) -> float:
        value = 1.0 - (1.0 + self.step / self.inv_gamma) ** -self.power
        return float(min(max(value, self.min_value), self.max_value))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        for p_ema, p in zip(self.model.parameters(), model.parameters()):
            p_ema.mul_(d).add_(p.detach(), alpha=1.0 - d)
        for b_ema, b in zip(self.model.buffers(), model.buffers()):
            b_ema.copy_(b)
        self.step += 1
