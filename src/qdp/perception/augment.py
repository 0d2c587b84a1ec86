"""Point-cloud augmentations in torch, batched ``(B, N, 3)`` (a single ``(N, 3)`` works too).

All keep the point count ``N`` fixed, so batches stay rectangular: where points are removed
(dropout, hidden-point removal) each removed point is replaced by a copy of a randomly chosen
kept point of the same cloud (pad by repetition). Functions that remove points also return the
``(B, N)`` source indices, so labels can follow with :func:`qdp.perception.sampling.gather_points`.
Randomness comes only from the ``torch.Generator`` passed in (CPU), for reproducibility.
"""

from __future__ import annotations

import math

import torch

from qdp.perception.sampling import _as_batched, gather_points


def _rand(shape, generator, device, normal=False):
    t = torch.randn(shape, generator=generator) if normal else torch.rand(shape, generator=generator)
    return t.to(device)


def point_noise(points, sigma: float = 0.002, clip: float | None = 0.005, generator=None) -> torch.Tensor:
    """Add i.i.d. Gaussian noise of std ``sigma`` (m) per coordinate, clipped to ``+-clip``."""
    p, single = _as_batched(points)
    n = _rand(p.shape, generator, p.device, normal=True) * sigma
    if clip is not None:
        n = n.clamp(-clip, clip)
    out = p + n
    return out[0] if single else out


def refill(keep: torch.Tensor, generator=None) -> torch.Tensor:
    """``(B, N)`` source indices that keep the points where ``keep (B, N)`` is true and replace
    the others by uniformly chosen kept points of the same cloud. A cloud with no kept point
    keeps all its points (and is reported nowhere: check ``keep.any(1)`` if that matters)."""
    B, N = keep.shape
    keep = keep.clone()
    keep[~keep.any(1)] = True
    ar = torch.arange(N, device=keep.device).expand(B, N)
    # kept indices first (stable order), then pick replacements among the first n_kept
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)
    n_kept = keep.sum(1, keepdim=True)
    pick = (_rand((B, N), generator, keep.device) * n_kept).long().clamp_max(N - 1)
    repl = torch.gather(order, 1, pick)
    return torch.where(keep, ar, repl)


def point_dropout(points, rate: float = 0.1, generator=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Drop each point with probability ``rate`` (replaced by repeats of kept points).

    Returns ``points (B, N, 3)`` and the source indices ``(B, N)``.
    """
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"dropout rate must be in [0, 1), got {rate}")
    p, single = _as_batched(points)
    keep = _rand(p.shape[:2], generator, p.device) >= rate
    idx = refill(keep, generator)
    out = gather_points(p, idx)
    return (out[0], idx[0]) if single else (out, idx)


def global_jitter(points, translation: float = 0.005, rotation_deg: float = 2.0,
                  about=None, generator=None) -> torch.Tensor:
    """A small rigid motion per cloud: a uniform translation in ``+-translation`` (m) per axis
    and a rotation about the vertical (world z) by a uniform angle in ``+-rotation_deg``,
    about ``about (3,)`` (default each cloud's centroid)."""
    p, single = _as_batched(points)
    B = p.shape[0]
    a = (_rand((B,), generator, p.device) * 2 - 1) * math.radians(rotation_deg)
    t = (_rand((B, 3), generator, p.device) * 2 - 1) * translation
    c, s = torch.cos(a), torch.sin(a)
    R = torch.zeros(B, 3, 3, dtype=p.dtype, device=p.device)
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    o = p.mean(1, keepdim=True) if about is None else torch.as_tensor(about, dtype=p.dtype, device=p.device).view(1, 1, 3)
    out = torch.einsum("bij,bnj->bni", R, p - o) + o + t[:, None].to(p.dtype)
    return out[0] if single else out


def visible_mask(points, viewpoints, angular_resolution_deg: float = 0.5, depth_tolerance: float = 0.01) -> torch.Tensor:
    """Which points a camera at each viewpoint sees (a z-buffer over viewing directions).

    Directions from the viewpoint are binned on a grid of ``angular_resolution_deg``; a point
    is visible from a viewpoint when it is within ``depth_tolerance`` (m) of the nearest point
    in its bin. A point is kept when any viewpoint sees it. The resolution must be coarser
    than the angular spacing of the points (else back faces show through the gaps):
    about ``spacing / distance`` radians.

    Args:
        points: ``(B, N, 3)`` or ``(N, 3)``, m.
        viewpoints: ``(V, 3)`` camera positions (world, m), the same for every cloud.

    Returns:
        ``(B, N)`` bool (``(N,)`` for one cloud).
    """
    p, single = _as_batched(points)
    v = torch.as_tensor(viewpoints, dtype=p.dtype, device=p.device).reshape(-1, 3)
    B, N, _ = p.shape
    res = math.radians(angular_resolution_deg)
    vis = torch.zeros(B, N, dtype=torch.bool, device=p.device)
    n_el = int(math.ceil(math.pi / res)) + 1
    n_az = int(math.ceil(2 * math.pi / res)) + 1
    for k in range(v.shape[0]):
        d = p - v[k]
        r = d.norm(dim=-1)
        az = torch.atan2(d[..., 1], d[..., 0])
        el = torch.asin((d[..., 2] / r.clamp_min(1e-9)).clamp(-1, 1))
        cell = ((el + math.pi / 2) / res).long().clamp(0, n_el - 1) * n_az + ((az + math.pi) / res).long().clamp(0, n_az - 1)
        key = cell + torch.arange(B, device=p.device).view(B, 1) * (n_el * n_az)
        zmin = torch.full((B * n_el * n_az,), float("inf"), dtype=p.dtype, device=p.device)
        zmin.scatter_reduce_(0, key.reshape(-1), r.reshape(-1), reduce="amin")
        vis |= r <= zmin[key] + depth_tolerance
    return vis[0] if single else vis


def remove_hidden(points, viewpoints, angular_resolution_deg: float = 0.5, depth_tolerance: float = 0.01,
                  generator=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Hidden-point removal from virtual cameras (:func:`visible_mask`); removed points are
    replaced by repeats of visible ones. Returns ``points (B, N, 3)`` and source indices ``(B, N)``."""
    p, single = _as_batched(points)
    keep = visible_mask(p, viewpoints, angular_resolution_deg, depth_tolerance)
    idx = refill(keep, generator)
    out = gather_points(p, idx)
    return (out[0], idx[0]) if single else (out, idx)
