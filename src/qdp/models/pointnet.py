"""PointNet: a shared per-point MLP followed by a symmetric max-pool (Qi et al., 2017).

Used by the query-centric encoder (the paper's Section IV-B) and, with LayerNorm and a projection,
as DP3's compact point encoder.
"""

from __future__ import annotations

import torch
from torch import nn


class PointNet(nn.Module):
    """Global feature of a point cloud.

    Args:
        in_dim: features per point (3 for XYZ).
        hidden: widths of the per-point layers, e.g. ``(64, 128, 256)``.
        out_dim: size of the projected global feature, or ``None`` to return the max-pooled
            feature of width ``hidden[-1]``.
        norm: ``"layer"`` (DP3), ``"none"``.
        pool: ``"max"`` (PointNet, DP3) or ``"maxmean"``: the max-pooled and the mean-pooled
            per-point features concatenated. A max-pool reads positions off the extreme points of
            a sparse cloud (precise to about the point spacing); a mean over hundreds of points
            averages that sampling noise away, so positions come out far more precisely.

    Shapes: ``points (B, N, in_dim)`` -> ``(B, out_dim)``. Invariant to the order of points.
    """

    def __init__(self, in_dim: int = 3, hidden: tuple[int, ...] = (64, 128, 256), out_dim: int | None = 256,
                 norm: str = "layer", pool: str = "max"):
        super().__init__()
        if norm not in ("layer", "none"):
            raise ValueError(f"norm must be 'layer' or 'none', got {norm!r}")
        if pool not in ("max", "maxmean"):
            raise ValueError(f"pool must be 'max' or 'maxmean', got {pool!r}")
        self.pool = pool
        layers: list[nn.Module] = []
        d = in_dim
        for i, h in enumerate(hidden):
            layers.append(nn.Linear(d, h))
            if norm == "layer":
                layers.append(nn.LayerNorm(h))
            if i < len(hidden) - 1:
                layers.append(nn.ReLU())
            d = h
        self.mlp = nn.Sequential(*layers)
        d_pool = d * (2 if pool == "maxmean" else 1)
        self.proj = nn.Sequential(nn.Linear(d_pool, out_dim), nn.LayerNorm(out_dim)) if out_dim else nn.Identity()
        self.out_dim = out_dim or d_pool

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if points.dim() != 3:
            raise ValueError(f"points must be (B, N, D), got shape {tuple(points.shape)}")
        f = self.mlp(points)                    # (B, N, H)
        g = f.max(dim=1).values
        if self.pool == "maxmean":
            g = torch.cat([g, f.mean(dim=1)], dim=-1)
        return self.proj(g)                     # (B, out_dim)
