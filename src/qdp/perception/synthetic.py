"""Synthetic scene clouds composed from part poses: the training-time point-cloud source.

As in the paper, the furniture is seen through points sampled from each part's mesh surface
and moved by the part's pose; the gripper is a cloud of the Panda hand and its two fingers
at the current tool pose and opening; the work table (and the corner fixture standing on it)
is a cloud of its surface inside the scene box.

**Canonical sets.** Each component is sampled once, area-weighted, with ``CANONICAL_POINTS``
i.i.d. surface points in its own frame (a part in its body frame, the gripper in the tool
centre frame with the fingers closed, the table in the world frame): part meshes by
:mod:`qdp.perception.meshes`, the hand from its data file by :mod:`qdp.perception.hand`, both
cached on disk under ``$QDP_CACHE/pointcloud`` (default ``~/.cache/qdp``) and in memory.

**Composition.** The ``n_points`` of a cloud are split over the components in proportion to
their surface areas (the same surface density everywhere, largest-remainder rounding, at
least ``MIN_POINTS_PER_COMPONENT`` each), so the count is exactly ``n_points``. A cloud takes
each component's points from a random contiguous window of its (already random) canonical
set — an i.i.d. area-weighted sample without repeats, at the cost of one slice — then
transforms them and shuffles the point order. Labels follow :mod:`qdp.perception.types`.

**Rig-like clouds** (opt-in, ``SyntheticCloud(rig_like=RigLike(viewpoints))``, numpy ``compose`` only): a
cloud is composed ``oversample`` times denser, then only what the static cameras can see is
kept (:func:`qdp.perception.augment.visible_mask` from their centres), the points within
``plane_distance`` of the table plane are removed as the rig's RANSAC plane removal removes
them, the D400-class depth noise of :mod:`qdp.perception.sensor` is applied along each point's
ray, and ``n_points`` are drawn from what is left. Off by default: the paper's protocol (and
the shipped models' training) uses the plain clouds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from qdp.assembly.cell import WORKSPACE_X, WORKSPACE_Y, FixtureSpec
from qdp.assembly.furniture import FurnitureSpec, PartKind, get_furniture
from qdp.assembly.transforms import quat_to_mat
from qdp.perception.augment import visible_mask
from qdp.perception.hand import gripper_geometry
from qdp.perception.meshes import CANONICAL_POINTS, canonical_part_points
from qdp.perception.sensor import depth_noise
from qdp.perception.types import BACKGROUND_LABEL, PointCloud, robot_label

MIN_POINTS_PER_COMPONENT = 16


@dataclass(frozen=True)
class RigLike:
    """Settings of rig-like synthetic clouds (module docstring).

    Attributes:
        viewpoints: ``(V, 3)`` world camera centres, m (the scene's four static cameras:
            :func:`qdp.policies.qdp.refine.static_camera_centres`; perception does not read the
            simulator's scene itself).
        oversample: the cloud is composed this many times denser before hiding.
        angular_resolution_deg / depth_tolerance: the z-buffer of
            :func:`~qdp.perception.augment.visible_mask`.
        plane_distance: points lower than this (m above the table) are removed (0: none).
        noise: a :class:`~qdp.perception.sensor.DepthNoise` with ``focal_px`` set, or None
            (default: ``depth_noise("d435")``).
    """

    viewpoints: tuple[tuple[float, float, float], ...]
    oversample: int = 4
    angular_resolution_deg: float = 0.6
    depth_tolerance: float = 0.008
    plane_distance: float = 0.004
    noise: object | None = field(default_factory=lambda: _default_noise())

    def centres(self) -> np.ndarray:
        return np.asarray(self.viewpoints, dtype=np.float64).reshape(-1, 3)


def _default_noise():
    return depth_noise("d435")

# Half-width (m) added around FurnitureBench's workspace (parts' centres lie inside it; their
# bodies, a tabletop's corner for one, reach up to ~0.06 m beyond).
SCENE_MARGIN = 0.06


def scene_box(z_max: float = 0.45, margin: float = SCENE_MARGIN) -> tuple[np.ndarray, np.ndarray]:
    """``(lo (3,), hi (3,))`` world box (m) of the scene: the cell's workspace in x and
    y widened by ``margin``, and ``z`` from 1 cm below the table to ``z_max``."""
    lo = np.array([WORKSPACE_X[0] - margin, WORKSPACE_Y[0] - margin, -0.01])
    hi = np.array([WORKSPACE_X[1] + margin, WORKSPACE_Y[1] + margin, z_max])
    return lo, hi


def background_points(lo: np.ndarray, hi: np.ndarray, n: int = CANONICAL_POINTS, seed: int = 0,
                      fixture: bool = True) -> tuple[np.ndarray, float]:
    """Area-weighted sample of the work-table surface (``z = 0``) inside the box's ``x, y``
    and, with ``fixture``, of the corner fixture's visible faces (top and four sides).
    Returns ``(points (n, 3) float32 world m, area m^2)``."""
    quads = [((lo[0], lo[1], 0.0), (hi[0] - lo[0], 0, 0), (0, hi[1] - lo[1], 0))]
    if fixture:
        fx = FixtureSpec()
        cx, cy = fx.corner
        t, h = fx.thickness, fx.height
        boxes = [  # (x0, y0, sx, sy) footprints of the front and side walls (as sim.scene builds them)
            (cx, cy - fx.front_length, t, fx.front_length),
            (cx - fx.side_length + t, cy, fx.side_length, t),
        ]
        for x0, y0, sx, sy in boxes:
            quads += [
                ((x0, y0, h), (sx, 0, 0), (0, sy, 0)),  # top
                ((x0, y0, 0), (sx, 0, 0), (0, 0, h)), ((x0, y0 + sy, 0), (sx, 0, 0), (0, 0, h)),
                ((x0, y0, 0), (0, sy, 0), (0, 0, h)), ((x0 + sx, y0, 0), (0, sy, 0), (0, 0, h)),
            ]
    o = np.array([q[0] for q in quads], float)
    a = np.array([q[1] for q in quads], float)
    b = np.array([q[2] for q in quads], float)
    areas = np.linalg.norm(np.cross(a, b), axis=1)
    rng = np.random.default_rng(seed)
    k = rng.choice(len(quads), size=4 * n, p=areas / areas.sum())
    u, v = rng.random((2, 4 * n))
    pts = o[k] + u[:, None] * a[k] + v[:, None] * b[k]
    inside = np.all((pts[:, :2] >= lo[:2]) & (pts[:, :2] <= hi[:2]), axis=1)
    pts = pts[inside][:n]
    area = float(areas.sum() * inside.mean())
    return pts.astype(np.float32), area


def split_budget(n: int, areas: np.ndarray, minimum: int = MIN_POINTS_PER_COMPONENT) -> np.ndarray:
    """``(K,)`` integer point counts summing to exactly ``n``, proportional to ``areas``
    (largest remainder), each at least ``minimum`` (when ``n >= K * minimum``)."""
    areas = np.asarray(areas, dtype=np.float64)
    K = len(areas)
    if n < K:
        raise ValueError(f"n_points={n} is fewer than the {K} components of the scene; ask for at least {K}")
    minimum = min(minimum, n // K)
    rest = n - minimum * K
    share = rest * areas / areas.sum()
    out = np.floor(share).astype(np.int64)
    order = np.argsort(-(share - out), kind="stable")
    out[order[: rest - int(out.sum())]] += 1
    return out + minimum


def _as_variants(spec: FurnitureSpec, shape_variant) -> dict[str, str]:
    if shape_variant is None:
        return {}
    if isinstance(shape_variant, str):
        return {p.name: shape_variant for p in spec.parts if p.kind == PartKind.LEG}
    v = dict(shape_variant)
    for name in v:
        spec.part(name)  # raises on an unknown part
    return v


class SyntheticCloud:
    """Scene clouds from part poses, the gripper pose and opening (numpy, fast).

    Args:
        furniture: a :class:`FurnitureSpec` or its name.
        n_points: points per cloud (exact).
        table: include the work-table surface and the corner fixture (label 0).
        gripper: include the hand and the fingers (label ``1 + P``).
        shape_variant: ``{part name: variant}`` as the environment's ``shape_variants``,
            or one variant name (e.g. ``"twisted"``) for every leg.
        seed: seed of the canonical samples' windows (and of ``cloud``'s random choices).
        box: ``(lo (3,), hi (3,))`` scene box whose ``x, y`` bound the table points
            (default :func:`scene_box`).
        robot: the robot whose gripper is drawn.
        rig_like: a :class:`RigLike` to make ``compose``'s clouds look like the rig's (default
            None: the plain clouds).

    Attributes:
        budgets: ``{label: points per cloud}`` at ``n_points``.
    """

    def __init__(self, furniture: FurnitureSpec | str, n_points: int = 4096, table: bool = True,
                 gripper: bool = True, shape_variant=None, seed: int = 0, box=None, robot: str = "panda",
                 rig_like: RigLike | None = None):
        self.spec = get_furniture(furniture) if isinstance(furniture, str) else furniture
        if int(n_points) <= 0:
            raise ValueError(f"n_points must be positive, got {n_points}")
        self.n_points = int(n_points)
        self.variants = _as_variants(self.spec, shape_variant)
        self.table, self.gripper = bool(table), bool(gripper)
        self.rig_like = rig_like
        self.rng = np.random.default_rng(seed)
        P = self.spec.n_parts
        self.n_parts = P
        comps: list[tuple[int, np.ndarray, float]] = []  # (label, canonical points, area)
        if self.table:
            lo, hi = scene_box() if box is None else (np.asarray(box[0]), np.asarray(box[1]))
            pts, area = background_points(lo, hi, seed=seed)
            comps.append((BACKGROUND_LABEL, pts, area))
        for i, p in enumerate(self.spec.parts):
            pts, area = canonical_part_points(self.spec.name, p.name, self.variants.get(p.name, "nominal"), seed=seed)
            comps.append((1 + i, pts, area))
        self._geo = None
        if self.gripper:
            self._geo = gripper_geometry(robot, seed=seed)
            for name, area in zip(("hand", "left", "right"), self._geo.areas):
                comps.append((robot_label(P), getattr(self._geo, name), float(area)))
        self._labels_of = np.array([c[0] for c in comps], dtype=np.int16)
        self._canon = [c[1] for c in comps]
        self._areas = np.array([c[2] for c in comps])
        self._kinds = (["table"] if self.table else []) + [f"part{i}" for i in range(P)] + \
            (["hand", "left", "right"] if self.gripper else [])
        self._budget_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        counts, _ = self._budget(self.n_points)
        self.budgets = {}
        for lab, c in zip(self._labels_of, counts):
            self.budgets[int(lab)] = self.budgets.get(int(lab), 0) + int(c)

    def _budget(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        if n not in self._budget_cache:
            counts = split_budget(n, self._areas)
            labels = np.repeat(self._labels_of, counts)
            self._budget_cache[n] = (counts, labels)
        return self._budget_cache[n]

    # ------------------------------------------------------------------ numpy
    def compose(self, part_poses, ee_pos=None, ee_quat=None, gripper_width: float = 0.0,
                rng: np.random.Generator | None = None, n_points: int | None = None,
                shuffle: bool = True) -> PointCloud:
        """One scene cloud.

        Args:
            part_poses: ``(P, 7)`` world poses (position m, wxyz quaternion) in
                ``FurnitureSpec.parts`` order.
            ee_pos: ``(3,)`` TCP position (m); ``ee_quat``: ``(4,)`` wxyz TCP orientation;
                ``gripper_width``: finger opening (m, negative values are read as 0).
                Needed when the gripper is drawn.
            rng: numpy generator for the sample windows and the shuffle (default the
                instance's, seeded at construction).
            n_points: override the instance's point count.
            shuffle: randomly permute the point order (else grouped by component).

        Returns:
            :class:`PointCloud` of exactly ``n_points`` points.
        """
        rng = self.rng if rng is None else rng
        if self.rig_like is not None:
            return self._compose_rig_like(part_poses, ee_pos, ee_quat, gripper_width, rng, n_points)
        poses = np.asarray(part_poses, dtype=np.float64)
        P = self.n_parts
        if poses.shape != (P, 7):
            raise ValueError(f"part_poses must have shape ({P}, 7) (position, wxyz quaternion), got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise ValueError("part_poses contain NaN or infinite values")
        n = self.n_points if n_points is None else int(n_points)
        counts, labels = self._budget(n)
        R = quat_to_mat(poses[:, 3:])  # (P, 3, 3)
        out = np.empty((n, 3), dtype=np.float32)
        if self.gripper:
            if ee_pos is None or ee_quat is None:
                raise ValueError("this SyntheticCloud draws the gripper: pass ee_pos (3,), ee_quat (4,) and gripper_width")
            ep = np.asarray(ee_pos, dtype=np.float64).reshape(3)
            Re = quat_to_mat(np.asarray(ee_quat, dtype=np.float64).reshape(4))
            w = float(np.asarray(gripper_width).reshape(-1)[0])
            if not np.isfinite(w):
                raise ValueError(f"gripper_width must be a finite opening in m, got {w}")
            w = max(w, 0.0)  # the simulator reports slightly negative widths when fingers squeeze
        s = 0
        for k, (kind, canon, c) in enumerate(zip(self._kinds, self._canon, counts)):
            M = len(canon)
            o = int(rng.integers(M))
            win = canon[o:o + c] if o + c <= M else np.take(canon, np.arange(o, o + c), axis=0, mode="wrap")
            if kind == "table":
                out[s:s + c] = win
            elif kind.startswith("part"):
                i = int(kind[4:])
                out[s:s + c] = win @ R[i].T.astype(np.float32) + poses[i, :3].astype(np.float32)
            else:
                if kind == "hand":
                    local = win
                elif self._geo.finger_offsets is None:
                    local = win + (0.5 * w * (self._geo.left_axis if kind == "left" else self._geo.right_axis)).astype(np.float32)
                else:  # a linkage gripper's fingers: their tabulated translation
                    local = win + self._geo.finger_offset(kind, w)
                out[s:s + c] = local @ Re.T.astype(np.float32) + ep.astype(np.float32)
            s += c
        if shuffle:
            perm = rng.permutation(n)
            return PointCloud(out[perm], labels[perm])
        return PointCloud(out, labels.copy())

    def _compose_rig_like(self, part_poses, ee_pos, ee_quat, gripper_width, rng, n_points) -> PointCloud:
        rl = self.rig_like
        n = self.n_points if n_points is None else int(n_points)
        self.rig_like = None
        try:
            dense = self.compose(part_poses, ee_pos, ee_quat, gripper_width, rng=rng,
                                 n_points=n * max(int(rl.oversample), 1), shuffle=False)
        finally:
            self.rig_like = rl
        cams = rl.centres()
        pts = dense.points
        keep = visible_mask(torch.from_numpy(np.ascontiguousarray(pts, dtype=np.float32)), cams,
                            rl.angular_resolution_deg, rl.depth_tolerance).numpy()
        if rl.plane_distance > 0:
            keep &= pts[:, 2] > rl.plane_distance
        idx = np.flatnonzero(keep)
        if len(idx) == 0:
            idx = np.arange(len(pts))
        pick = idx[rng.choice(len(idx), size=n, replace=len(idx) < n)]
        out = pts[pick]
        if rl.noise is not None:
            out = rl.noise.perturb_points(out, cams, rng)
        return PointCloud(np.asarray(out, np.float32), dense.labels[pick].copy())

    def cloud(self, obs: dict) -> PointCloud:
        """Scene cloud of an environment observation (``parts``, ``robot`` entries)."""
        try:
            parts = obs["parts"]
            r = obs["robot"]
            return self.compose(parts, r["ee_pos"], r["ee_quat"], float(np.asarray(r["gripper_width"]).reshape(-1)[0]))
        except KeyError as e:
            raise ValueError(f"observation lacks {e}; expected obs['parts'] and obs['robot'][ee_pos|ee_quat|gripper_width]") from None

    # ------------------------------------------------------------------ torch
    def compose_batch(self, part_poses, ee_pos=None, ee_quat=None, width=None,
                      n_points: int | None = None, generator=None, shuffle: bool = True):
        """Batched composition in torch (on the device of ``part_poses``).

        Args:
            part_poses: ``(B, P, 7)`` tensor (position m, wxyz quaternion).
            ee_pos: ``(B, 3)``; ee_quat: ``(B, 4)`` wxyz; width: ``(B,)`` opening (m).
            n_points: points per cloud (default the instance's).
            generator: ``torch.Generator`` (CPU) for windows and shuffles.
            shuffle: permute each cloud's points.

        Returns:
            ``points (B, N, 3)`` float32 (world, m) and ``labels (B, N)`` int64.
        """
        poses = torch.as_tensor(part_poses)
        if poses.ndim != 3 or poses.shape[1:] != (self.n_parts, 7):
            raise ValueError(f"part_poses must have shape (B, {self.n_parts}, 7), got {tuple(poses.shape)}")
        dev = poses.device
        poses = poses.to(torch.float32)
        B = poses.shape[0]
        n = self.n_points if n_points is None else int(n_points)
        counts, labels = self._budget(n)
        canon_t = self._torch_canon(dev)
        R = _quat_to_mat_torch(poses[..., 3:])  # (B, P, 3, 3)
        if self.gripper:
            if ee_pos is None or ee_quat is None or width is None:
                raise ValueError("this SyntheticCloud draws the gripper: pass ee_pos (B, 3), ee_quat (B, 4), width (B,)")
            ep = torch.as_tensor(ee_pos, dtype=torch.float32, device=dev).reshape(B, 3)
            Re = _quat_to_mat_torch(torch.as_tensor(ee_quat, dtype=torch.float32, device=dev).reshape(B, 4))
            w = torch.as_tensor(width, dtype=torch.float32, device=dev).reshape(B).clamp_min(0.0)
        chunks = []
        for kind, canon, c in zip(self._kinds, canon_t, counts):
            M = canon.shape[0]
            off = torch.randint(0, M, (B, 1), generator=generator).to(dev)
            idx = (off + torch.arange(int(c), device=dev)) % M
            win = canon[idx]  # (B, c, 3)
            if kind == "table":
                chunks.append(win)
            elif kind.startswith("part"):
                i = int(kind[4:])
                chunks.append(torch.einsum("bij,bnj->bni", R[:, i], win) + poses[:, i, None, :3])
            else:
                if kind != "hand" and self._geo.finger_offsets is None:
                    axis = self._axis_t[kind].to(dev)
                    win = win + 0.5 * w.view(B, 1, 1) * axis
                elif kind != "hand":  # a linkage gripper's fingers: their tabulated translation
                    win = win + self._geo.finger_offsets_torch(kind, w)[:, None]
                chunks.append(torch.einsum("bij,bnj->bni", Re, win) + ep[:, None])
        pts = torch.cat(chunks, dim=1)
        lab = torch.as_tensor(labels.astype(np.int64), device=dev).expand(B, n)
        if shuffle:
            perm = torch.argsort(torch.rand(B, n, generator=generator), dim=1).to(dev)
            pts = torch.gather(pts, 1, perm.unsqueeze(-1).expand(B, n, 3))
            lab = torch.gather(lab, 1, perm)
        return pts, lab.contiguous()

    def _torch_canon(self, dev):
        key = str(dev)
        cache = getattr(self, "_tc", {})
        if key not in cache:
            cache[key] = [torch.tensor(np.array(c), device=dev) for c in self._canon]
            self._tc = cache
            if self._geo is not None:
                self._axis_t = {"left": torch.as_tensor(self._geo.left_axis, dtype=torch.float32),
                                "right": torch.as_tensor(self._geo.right_axis, dtype=torch.float32)}
        return cache[key]


def _quat_to_mat_torch(q):
    """``(..., 4)`` wxyz quaternions -> ``(..., 3, 3)`` rotation matrices (torch)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(*q.shape[:-1], 3, 3)
