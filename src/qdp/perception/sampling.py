"""Down-sampling of point clouds in torch: farthest-point, voxel grid and random.

Everything here runs on CPU or GPU tensors (the device of the input) with nothing beyond
torch. Batched functions take ``(B, N, 3)``; single clouds may be given as ``(N, 3)``.

**Fewer points than requested.** When ``k > N``, :func:`farthest_point_sample` and
:func:`random_sample` return every point once and then *repeat* points to reach ``k``
(pad by repetition): FPS repeats its own ordering from the start (``idx[j] = idx[j mod N]``),
random sampling draws the extra indices uniformly. Duplicated points change no max-pooled
feature, so a PointNet sees the same cloud. A cloud with no points raises ``ValueError``.
"""

from __future__ import annotations

import numpy as np
import torch


def _as_batched(points) -> tuple[torch.Tensor, bool]:
    p = torch.as_tensor(points)
    if p.ndim == 2:
        p, single = p.unsqueeze(0), True
    elif p.ndim == 3:
        single = False
    else:
        raise ValueError(f"points must have shape (N, 3) or (B, N, 3), got {tuple(p.shape)}")
    if p.shape[-1] != 3:
        shape = tuple(p.shape[1:]) if single else tuple(p.shape)
        raise ValueError(f"points must have shape (N, 3) or (B, N, 3), got {shape}")
    if p.shape[1] == 0:
        raise ValueError("the point cloud is empty (0 points); nothing to sample from")
    if not p.is_floating_point():
        p = p.float()
    return p, single


def _check_k(k: int) -> int:
    k = int(k)
    if k <= 0:
        raise ValueError(f"the number of points to keep must be positive, got {k}")
    return k


def pad_indices(n: int, k: int, device=None) -> torch.Tensor:
    """``(k,)`` indices into ``n`` points: ``0..n-1`` then repeated cyclically (pad by repetition)."""
    if n <= 0:
        raise ValueError("the point cloud is empty (0 points); cannot pad by repetition")
    return torch.arange(_check_k(k), device=device) % n


def farthest_point_sample(points, k: int, start: str | int = "first",
                          generator: torch.Generator | None = None) -> torch.Tensor:
    """Iterative farthest-point sampling.

    Args:
        points: ``(B, N, 3)`` (or ``(N, 3)``) tensor or array, any unit.
        k: points to keep. ``k > N`` pads by repetition (module docstring).
        start: index of the first point (same for every cloud), ``"first"`` (index 0) or
            ``"random"`` (one per cloud, from ``generator``).
        generator: torch generator for ``start="random"``.

    Returns:
        ``(B, k)`` int64 indices (``(k,)`` for a single cloud). For ``k <= N`` and a cloud
        of at least ``k`` distinct points they are distinct, and each new point is the one
        farthest from those already chosen (so the covering radius is at most twice the
        optimum's).
    """
    p, single = _as_batched(points)
    k = _check_k(k)
    B, N, _ = p.shape
    m = min(k, N)
    dev = p.device
    idx = torch.empty(B, m, dtype=torch.long, device=dev)
    if start == "first":
        cur = torch.zeros(B, dtype=torch.long, device=dev)
    elif start == "random":
        cur = torch.randint(0, N, (B,), generator=generator, device="cpu").to(dev)
    elif isinstance(start, (int, np.integer)) and 0 <= int(start) < N:
        cur = torch.full((B,), int(start), dtype=torch.long, device=dev)
    else:
        raise ValueError(f"start must be 'first', 'random' or an index in [0, {N}), got {start!r}")
    # coordinates as separate contiguous (B, N) rows and in-place updates: 3-4x faster on CPU
    # than ((p - c) ** 2).sum(-1), with identical results
    x, y, z = (c.contiguous() for c in p.unbind(-1))
    dist = torch.full((B, N), float("inf"), dtype=p.dtype, device=dev)
    d = torch.empty_like(dist)
    t = torch.empty_like(dist)
    cur = cur.view(B, 1)
    for j in range(m):
        idx[:, j] = cur[:, 0]
        torch.sub(x, x.gather(1, cur), out=d)
        d.mul_(d)
        torch.sub(y, y.gather(1, cur), out=t)
        d.addcmul_(t, t)
        torch.sub(z, z.gather(1, cur), out=t)
        d.addcmul_(t, t)
        torch.minimum(dist, d, out=dist)
        cur = torch.argmax(dist, dim=1, keepdim=True)
    if k > N:
        idx = idx[:, pad_indices(m, k, dev)]
    return idx[0] if single else idx


def random_sample(points, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Uniform random sub-sampling without replacement, the fast option.

    Args:
        points: ``(B, N, 3)`` (or ``(N, 3)``).
        k: points to keep; ``k > N`` keeps all ``N`` and pads with uniformly drawn repeats.
        generator: torch generator (CPU) for reproducible draws.

    Returns:
        ``(B, k)`` int64 indices (``(k,)`` for a single cloud).
    """
    p, single = _as_batched(points)
    k = _check_k(k)
    B, N, _ = p.shape
    if k <= N:
        idx = torch.argsort(torch.rand(B, N, generator=generator), dim=1)[:, :k]
    else:
        perm = torch.argsort(torch.rand(B, N, generator=generator), dim=1)
        extra = torch.randint(0, N, (B, k - N), generator=generator)
        idx = torch.cat([perm, extra], dim=1)
    idx = idx.to(p.device)
    return idx[0] if single else idx


def gather_points(x, idx) -> torch.Tensor:
    """Pick rows: ``x (B, N, C)`` or labels ``(B, N)`` at ``idx (B, k)``; or ``x (N, ...)`` at ``idx (k,)``."""
    x = torch.as_tensor(x)
    idx = torch.as_tensor(idx, device=x.device)
    if idx.ndim == 1:
        return x[idx]
    if x.ndim == 2:
        return torch.gather(x, 1, idx)
    return torch.gather(x, 1, idx.unsqueeze(-1).expand(*idx.shape, x.shape[-1]))


def voxel_downsample(points, voxel_size: float, labels=None, origin=None):
    """Voxel-grid down-sampling: one point per occupied voxel, at the mean of its points.

    Args:
        points: ``(N, 3)`` tensor/array (metres), or ``(B, N, 3)`` for a batch.
        voxel_size: edge of the cubic voxels, same unit as the points (> 0).
        labels: optional ``(N,)`` (or ``(B, N)``) integer labels; a voxel takes the label of
            its point nearest to the voxel's mean.
        origin: ``(3,)`` corner of the grid (default: the coordinate minimum of all points).

    Returns:
        For one cloud ``(M, 3)`` points (and ``(M,)`` labels when given), ``M`` the number of
        occupied voxels, ordered by voxel; for a batch, lists of those per cloud (each cloud
        keeps its own ``M``).
    """
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    p, single = _as_batched(points)
    B, N, _ = p.shape
    lab = None
    if labels is not None:
        lab = torch.as_tensor(labels, device=p.device)
        lab = lab.reshape(B, N)
    o = p.reshape(-1, 3).amin(0) if origin is None else torch.as_tensor(origin, dtype=p.dtype, device=p.device)
    q = torch.floor((p - o) / voxel_size).long()  # (B, N, 3)
    q = q - q.reshape(-1, 3).amin(0)
    ext = q.reshape(-1, 3).amax(0) + 1
    key = ((torch.arange(B, device=p.device).view(B, 1) * ext[0] + q[..., 0]) * ext[1] + q[..., 1]) * ext[2] + q[..., 2]
    key = key.reshape(-1)
    uniq, inv = torch.unique(key, return_inverse=True)
    V = uniq.numel()
    flat = p.reshape(-1, 3)
    sums = torch.zeros(V, 3, dtype=p.dtype, device=p.device).index_add_(0, inv, flat)
    cnt = torch.zeros(V, dtype=p.dtype, device=p.device).index_add_(0, inv, torch.ones_like(flat[:, 0]))
    mean = sums / cnt.unsqueeze(1)
    vb = torch.div(uniq, ext[0] * ext[1] * ext[2], rounding_mode="floor")  # batch of each voxel
    vlab = None
    if lab is not None:
        d = ((flat - mean[inv]) ** 2).sum(1)
        order = torch.argsort(d)
        order = order[torch.argsort(inv[order], stable=True)]
        first = torch.ones(order.numel(), dtype=torch.bool, device=p.device)
        first[1:] = inv[order][1:] != inv[order][:-1]
        vlab = lab.reshape(-1)[order[first]]
    if single:
        return (mean, vlab) if lab is not None else mean
    outs = [mean[vb == b] for b in range(B)]
    if lab is None:
        return outs
    return outs, [vlab[vb == b] for b in range(B)]


def nearest_distances(a, b, max_floats: int = 1 << 24) -> torch.Tensor:
    """For each point of ``a (N, 3)`` the distance to its nearest neighbour in ``b (M, 3)``.

    Exact (brute force), chunked over ``a`` so that at most ``max_floats`` distances are held
    at once. Returns ``(N,)``.
    """
    a = torch.as_tensor(a, dtype=torch.float32)
    b = torch.as_tensor(b, dtype=torch.float32, device=a.device)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != 3 or b.shape[1] != 3:
        raise ValueError(f"expected (N, 3) and (M, 3) clouds, got {tuple(a.shape)} and {tuple(b.shape)}")
    if b.shape[0] == 0:
        raise ValueError("the reference cloud is empty; no nearest neighbour exists")
    chunk = max(1, int(max_floats) // b.shape[0])
    out = torch.empty(a.shape[0], dtype=a.dtype, device=a.device)
    for s in range(0, a.shape[0], chunk):
        out[s:s + chunk] = torch.cdist(a[s:s + chunk], b).amin(1)
    return out


def knn_mean_distance(points, k: int, chunk: int = 2048) -> torch.Tensor:
    """Mean distance of each point of ``points (N, 3)`` to its ``k`` nearest other points; ``(N,)``."""
    p = torch.as_tensor(points, dtype=torch.float32)
    n = p.shape[0]
    k = min(int(k), n - 1)
    if k < 1:
        return torch.zeros(n, dtype=p.dtype, device=p.device)
    out = torch.empty(n, dtype=p.dtype, device=p.device)
    for s in range(0, n, chunk):
        d = torch.cdist(p[s:s + chunk], p)
        out[s:s + chunk] = d.topk(k + 1, dim=1, largest=False).values[:, 1:].mean(1)
    return out


def chamfer_distance(a, b) -> float:
    """Symmetric chamfer distance ``0.5 * (mean_a min_b |a - b| + mean_b min_a |a - b|)``.

    Euclidean (not squared) nearest-neighbour distances, in the unit of the points.
    """
    return 0.5 * float(nearest_distances(a, b).mean() + nearest_distances(b, a).mean())


def covering_radius(points, subset) -> float:
    """Largest distance from a point of ``points (N, 3)`` to the nearest of ``subset (k, 3)``."""
    return float(nearest_distances(points, subset).max())
