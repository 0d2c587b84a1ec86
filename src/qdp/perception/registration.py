"""Model-based rigid registration: refine a part's pose by fitting its known surface to a cloud.

A trimmed ICP (Besl & McKay 1992; trimming as in Chetverikov et al. 2002), batched in torch over
environments and initial hypotheses (:func:`icp_grid`). Each iteration matches every scene point
to the nearest point of the part's surface at the current pose — one lookup on a
:class:`SurfaceGrid` —, keeps the pairs closer than the iteration's trimming radius, and solves
for the rigid update: point-to-plane (Chen & Medioni 1992, the default when the grid has
normals) or point-to-point (the weighted orthogonal Procrustes problem, Kabsch). The radii shrink over the iterations, so the fit first pulls in from a
coarse estimate several millimetres off and then ignores the clutter beside the part (the
gripper's fingers, the tabletop under a leg).

Matching scene points to the model (and not the model to the scene) keeps the fit right when
only part of the surface is seen (a rendered depth cloud sees one side of a part).

Shapes: ``B`` batch, ``H`` hypotheses per batch element, ``N`` scene points, ``K`` model
points. Units: metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

DEFAULT_RADII = (0.012, 0.008, 0.006, 0.004, 0.003, 0.003, 0.0025, 0.0025)


@dataclass(frozen=True)
class IcpResult:
    """``R (B, 3, 3)`` body-to-world rotation, ``t (B, 3)`` m, ``inliers (B,)`` matched scene
    points in the last iteration, ``rms (B,)`` m of their distances, ``hypothesis (B,)`` the
    initial hypothesis that won."""

    R: torch.Tensor
    t: torch.Tensor
    inliers: torch.Tensor
    rms: torch.Tensor
    hypothesis: torch.Tensor


def kabsch(src: torch.Tensor, dst: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted rigid fit ``R src + t ~ dst``: ``src, dst (B, N, 3)``, ``w (B, N)`` >= 0 ->
    ``R (B, 3, 3)`` (a proper rotation), ``t (B, 3)``. A batch element without weight gets the
    identity."""
    ws = w.sum(-1, keepdim=True).clamp_min(1e-9)  # (B, 1)
    cs = (w[..., None] * src).sum(1) / ws
    cd = (w[..., None] * dst).sum(1) / ws
    H = torch.einsum("bn,bni,bnj->bij", w, src - cs[:, None], dst - cd[:, None])
    U, _, Vh = torch.linalg.svd(H)
    d = torch.sign(torch.det(Vh.transpose(-1, -2) @ U.transpose(-1, -2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = Vh.transpose(-1, -2) @ D @ U.transpose(-1, -2)
    empty = w.sum(-1) <= 0
    if empty.any():
        R = torch.where(empty[:, None, None], torch.eye(3, dtype=R.dtype, device=R.device).expand_as(R), R)
    t = cd - (R @ cs[..., None])[..., 0]
    return R, t


def rot_about(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` about unit ``axis (..., 3)`` by ``angle (...)`` rad (Rodrigues)."""
    a = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    c, s = torch.cos(angle)[..., None, None], torch.sin(angle)[..., None, None]
    z = torch.zeros_like(a[..., 0])
    Kx = torch.stack([torch.stack([z, -a[..., 2], a[..., 1]], -1),
                      torch.stack([a[..., 2], z, -a[..., 0]], -1),
                      torch.stack([-a[..., 1], a[..., 0], z], -1)], -2)
    eye = torch.eye(3, dtype=a.dtype, device=a.device).expand(Kx.shape)
    return eye + s * Kx + (1 - c) * (Kx @ Kx)


# ----------------------------------------------------------------------------- surface grids
class SurfaceGrid:
    """Nearest surface point (and its normal) of a part on a voxel grid in the part's body frame.

    ``nearest[i, j, k]`` is the model point closest to the centre of voxel ``(i, j, k)`` (NaN
    farther than ``margin`` from the surface), so matching a scene point to the model is one
    lookup instead of a search (the match is off by at most about half a voxel diagonal).
    Built by jump flooding (Rong & Tan 2006) from the model points, in torch.

    Attributes: ``lo (3,)`` m, the corner voxel's centre; ``voxel`` m; ``nearest (X, Y, Z, 3)``
    float32 body-frame m; ``normals (X, Y, Z, 3)`` unit (or None).
    """

    def __init__(self, lo: torch.Tensor, voxel: float, nearest: torch.Tensor, normals: torch.Tensor | None = None):
        self.lo, self.voxel, self.nearest = lo.float(), float(voxel), nearest.float()
        self.normals = None if normals is None else normals.float()
        self.shape = torch.tensor(nearest.shape[:3])
        X, Y, Z = nearest.shape[:3]
        self._strides = torch.tensor([Y * Z, Z, 1])
        # one flat table [nearest, normal, valid] for a single index_select per lookup
        n = torch.zeros_like(self.nearest) if self.normals is None else self.normals
        valid = torch.isfinite(self.nearest[..., :1]).float()
        self._table = torch.cat([torch.nan_to_num(self.nearest), n, valid], -1).reshape(-1, 7)

    @classmethod
    def build(cls, points, voxel: float = 0.001, margin: float = 0.012, normals=None) -> "SurfaceGrid":
        """Grid over the bounding box of ``points (K, 3)`` (body frame, m) widened by ``margin``;
        ``normals (K, 3)``: the points' surface normals, kept for point-to-plane fits."""
        p = torch.tensor(np.asarray(points, dtype=np.float32)).reshape(-1, 3)
        if len(p) == 0:
            raise ValueError("SurfaceGrid.build needs model points")
        if not voxel > 0 or not margin >= 0:
            raise ValueError(f"voxel must be > 0 and margin >= 0 (m), got {voxel}, {margin}")
        nrm = None if normals is None else torch.tensor(np.asarray(normals, dtype=np.float32)).reshape(-1, 3)
        if nrm is not None and nrm.shape != p.shape:
            raise ValueError(f"normals must match points {tuple(p.shape)}, got {tuple(nrm.shape)}")
        lo = p.min(0).values - margin
        shape = (((p.max(0).values + margin - lo) / voxel).ceil().long() + 1).tolist()
        X, Y, Z = shape
        axes = [lo[i] + voxel * torch.arange(n, dtype=torch.float32) for i, n in enumerate(shape)]
        centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)  # (X, Y, Z, 3)
        cell = ((p - lo) / voxel).round().long()
        d = (p - (lo + cell * voxel)).norm(dim=-1)
        flat = (cell[:, 0] * Y + cell[:, 1]) * Z + cell[:, 2]
        uniq, inv = torch.unique(flat, return_inverse=True)
        dmin = torch.full((len(uniq),), float("inf")).scatter_reduce(0, inv, d, "amin")
        win = torch.nonzero(d <= dmin[inv])[:, 0]
        best = torch.full((X * Y * Z,), -1, dtype=torch.long)
        best[flat[win]] = win
        best = best.view(X, Y, Z)
        pad = torch.cat([p, torch.full((1, 3), float("inf"))])  # index -1 -> inf

        def dist(idx):
            return (pad[idx] - centres).norm(dim=-1)

        bestd = dist(best)
        step, reach = 1, int(np.ceil(margin / voxel)) + 1
        while step * 2 <= reach:
            step *= 2
        steps = []
        while step >= 1:
            steps.append(step)
            step //= 2
        for s in steps + [1]:
            for dx in (-s, 0, s):
                for dy in (-s, 0, s):
                    for dz in (-s, 0, s):
                        if dx == dy == dz == 0:
                            continue
                        cand = _shifted(best, (dx, dy, dz))
                        cd = dist(cand)
                        better = cd < bestd
                        best = torch.where(better, cand, best)
                        bestd = torch.where(better, cd, bestd)
        far = (bestd > margin + voxel) | (best < 0)
        nearest = pad[best].clone()
        nearest[far] = float("nan")
        return cls(lo, voxel, nearest, None if nrm is None else nrm[best.clamp_min(0)])

    def lookup(self, xb: torch.Tensor):
        """Body-frame points ``(..., 3)`` -> nearest model points ``(..., 3)``, their normals
        ``(..., 3)`` (zeros without normals) and a validity mask ``(...)`` (False outside the
        grid or farther than its margin)."""
        if self._table.device != xb.device:
            self._table, self._strides, self.shape = (self._table.to(xb.device), self._strides.to(xb.device),
                                                     self.shape.to(xb.device))
        idx = ((xb - self.lo.to(xb)) / self.voxel).round().long()
        inside = ((idx >= 0) & (idx < self.shape)).all(-1)
        flat = (torch.minimum(idx.clamp_min(0), self.shape - 1) * self._strides).sum(-1)
        row = self._table.index_select(0, flat.reshape(-1)).reshape(xb.shape[:-1] + (7,))
        return row[..., :3], row[..., 3:6], inside & (row[..., 6] > 0)

    def state_dict(self) -> dict[str, np.ndarray]:
        d = {"lo": self.lo.numpy(), "voxel": np.array(self.voxel), "nearest": self.nearest.numpy()}
        if self.normals is not None:
            d["normals"] = self.normals.numpy()
        return d

    @classmethod
    def from_state_dict(cls, d: dict) -> "SurfaceGrid":
        n = d.get("normals")
        return cls(torch.as_tensor(np.asarray(d["lo"])), float(d["voxel"]), torch.as_tensor(np.asarray(d["nearest"])),
                   None if n is None else torch.as_tensor(np.asarray(n)))


def _shifted(t: torch.Tensor, off: tuple[int, int, int]) -> torch.Tensor:
    """``out[i] = t[i + off]`` over the first three axes, ``-1`` where ``i + off`` falls outside."""
    out = torch.full_like(t, -1)
    src, dst = [], []
    for o, n in zip(off, t.shape[:3]):
        if o >= 0:
            src.append(slice(o, n))
            dst.append(slice(0, n - o))
        else:
            src.append(slice(0, n + o))
            dst.append(slice(-o, n))
    out[tuple(dst)] = t[tuple(src)]
    return out


def compact(points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Move each row's masked points to the front and cut to the largest count:
    ``(B, N, 3)``, ``(B, N)`` -> ``(B, M, 3)``, ``(B, M)`` with ``M <= N`` (at least 1)."""
    m = int(mask.sum(-1).max().clamp_min(1))
    order = torch.argsort((~mask).to(torch.int8), dim=-1, stable=True)[:, :m]
    return torch.gather(points, 1, order[..., None].expand(-1, -1, 3)), torch.gather(mask, 1, order)


def _plane_step(p: torch.Tensor, x: torch.Tensor, n: torch.Tensor, w: torch.Tensor, damping: float):
    """One Gauss-Newton step of point-to-plane alignment in the world frame: the small rotation
    ``omega (B, 3)`` and translation ``v (B, 3)`` that move the model points ``p`` towards the
    planes through their matches ``x`` with normals ``n`` (all ``(B, M, 3)``, weights ``w (B, M)``)."""
    a = torch.cat([torch.cross(p, n, dim=-1), n], -1)  # (B, M, 6)
    b = ((x - p) * n).sum(-1)  # (B, M)
    A = torch.einsum("bm,bmi,bmj->bij", w, a, a)
    g = torch.einsum("bm,bmi,bm->bi", w, a, b)
    scale = A.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1e-12)
    A = A + damping * scale[:, None, None] * torch.eye(6, dtype=A.dtype, device=A.device)
    d = torch.linalg.solve(A, g[..., None])[..., 0]
    return d[:, :3], d[:, 3:]


def icp_grid(scene: torch.Tensor, grid: SurfaceGrid, R0: torch.Tensor, t0: torch.Tensor,
             radii: tuple[float, ...] = DEFAULT_RADII, mask: torch.Tensor | None = None,
             min_inliers: int = 8, plane: bool | None = None, damping: float = 1e-3,
             prune_after: int = 2, keep: int = 2) -> IcpResult:
    """Fit a part (its :class:`SurfaceGrid`) to ``scene`` from ``H`` starting poses each and
    keep the best: most inliers at the last radius, then the smallest rms.

    Args:
        scene: ``(B, N, 3)`` world points; mask: ``(B, N)`` bool, points that may be matched
            (default all; e.g. the robot's own points removed).
        R0, t0: ``(B, H, 3, 3)``, ``(B, H, 3)`` initial body-to-world poses.
        plane: point-to-plane steps (Chen & Medioni 1992; default when the grid has normals),
            which slide along flat faces in a few iterations where point-to-point steps crawl;
            damping: their Levenberg damping, relative to the normal matrix's mean diagonal.
        prune_after / keep: after this many iterations only the ``keep`` best hypotheses of
            each batch element go on (0 keeps all).
        min_inliers: fewer matched points than this leave a start's pose unchanged.

    Returns an :class:`IcpResult`.
    """
    if scene.dim() != 3 or scene.shape[-1] != 3:
        raise ValueError(f"scene must be (B, N, 3), got {tuple(scene.shape)}")
    B, N, _ = scene.shape
    if R0.shape[:1] != (B,) or R0.shape[-2:] != (3, 3) or t0.shape != R0.shape[:2] + (3,):
        raise ValueError(f"R0 must be (B, H, 3, 3) and t0 (B, H, 3) with B={B}, got {tuple(R0.shape)}, {tuple(t0.shape)}")
    if not radii:
        raise ValueError("icp_grid needs at least one trimming radius")
    plane = grid.normals is not None if plane is None else plane
    if plane and grid.normals is None:
        raise ValueError("point-to-plane ICP needs a SurfaceGrid built with normals")
    allowed = (torch.ones(B, N, dtype=torch.bool, device=scene.device) if mask is None else mask.bool())
    scene, allowed = compact(scene.float(), allowed)
    N = scene.shape[1]
    H = R0.shape[1]
    R = R0.reshape(B * H, 3, 3).float()
    t = t0.reshape(B * H, 3).float()

    def expand(h):
        return (scene[:, None].expand(B, h, N, 3).reshape(B * h, N, 3),
                allowed[:, None].expand(B, h, N).reshape(B * h, N))

    x, allow = expand(H)
    inl = torch.zeros(B * H, dtype=torch.long, device=scene.device)
    rms = torch.zeros(B * H, device=scene.device)
    for it, r in enumerate(radii):
        if it == prune_after and H > keep > 0:
            score = (inl.float() - rms / (r + 1e-12) * 1e-3).view(B, H)
            top = score.topk(keep, dim=-1).indices  # (B, keep)
            b = torch.arange(B, device=scene.device)[:, None]
            R = R.view(B, H, 3, 3)[b, top].reshape(B * keep, 3, 3)
            t = t.view(B, H, 3)[b, top].reshape(B * keep, 3)
            H = keep
            x, allow = expand(H)
        allowed_h = allow
        xb = (x - t[:, None]) @ R  # world -> body: R^T (x - t), row-vector form
        near, nrm, ok = grid.lookup(xb)
        d2 = (xb - near).square().sum(-1)
        w = (allowed_h & ok & (d2 <= r * r)).float()
        inl = w.sum(-1).long()
        rms = ((d2 * w).sum(-1) / w.sum(-1).clamp_min(1)).sqrt()
        if plane:
            pw = near @ R.transpose(-1, -2) + t[:, None]
            omega, v = _plane_step(pw, x, nrm @ R.transpose(-1, -2), w, damping)
            dR = rot_about(torch.where(omega.norm(dim=-1, keepdim=True) > 1e-12, omega, torch.ones_like(omega)),
                           omega.norm(dim=-1))
            Rn, tn = dR @ R, (dR @ t[..., None])[..., 0] + v
        else:
            Rn, tn = kabsch(near, x, w)
        good = inl >= min_inliers
        R = torch.where(good[:, None, None], Rn, R)
        t = torch.where(good[:, None], tn, t)
    inl, rms = inl.view(B, H), rms.view(B, H)
    score = inl.float() - rms / (radii[-1] + 1e-12) * 1e-3
    best = score.argmax(-1)
    b = torch.arange(B, device=scene.device)
    return IcpResult(R.view(B, H, 3, 3)[b, best], t.view(B, H, 3)[b, best], inl[b, best], rms[b, best], best)
