"""Model-based refinement of the encoder's estimates (our addition to the paper's low level).

The query-centric encoder places a part to a few millimetres (a max-pooled feature of a
1024-point scene cloud cannot do much better), while a leg's peg has about 1.5 mm of clearance
in its hole. The parts' shapes are known — they are the furniture's meshes the simulator and the
synthetic clouds use — so :class:`GeometricRefiner` fits them to the cloud, starting from the
encoder's estimate, with the trimmed ICP of :mod:`qdp.perception.registration`:

* **the queried part**: its surface is fitted from the encoder's pose; a leg's turn about its own
  axis is not estimated by the encoder (the rotation-invariant form drops it), so the fit starts
  from several turns and keeps the one that explains the most points;
* **the contact point**: its base part (the tabletop) is fitted from headings all around, placed
  so the queried hole sits at the encoder's contact estimate; the refined contact is the one of
  the base part's symmetric copies of the hole nearest that estimate.

The robot's own points (hand and fingers at the known tool pose and opening) are never matched:
fingers press on a held leg's faces and would otherwise pull the fit. A fit that moves farther
than ``max_shift`` from the encoder's estimate, or explains too few points, is rejected and the
encoder's estimate kept. Assumes the nominal part shapes (a part of another shape is fitted with
the nominal mesh).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import torch

from qdp.assembly.furniture import FurnitureSpec, PartKind
from qdp.assembly.skills import SKILL_NAMES, Skill
from qdp.assembly.transforms import mat_to_quat, quat_to_mat
from qdp.perception.registration import DEFAULT_RADII, IcpResult, SurfaceGrid, compact, icp_grid, rot_about
from qdp.perception.registration import _plane_step
from qdp.perception.hand import gripper_geometry
from qdp.perception.meshes import CANONICAL_POINTS, canonical_part_points, load_obj, part_mesh, sample_surface
from qdp.perception.meshes import cached_arrays as _cached
from qdp.perception.meshes import file_tag as _file_tag
from qdp.policies.qdp.states import folded_heading, leg_swing
from qdp.sim.scene import DEFAULT_CAMERAS

_RX90 = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # body y -> world z
_Z = torch.tensor([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class RefineConfig:
    """Settings of :class:`GeometricRefiner` (m, counts).

    voxel / margin: the surface grids' voxel size and reach. radii: ICP trimming radius of each
    iteration. self_filter: scene points this close to the hand's or fingers' surface are not
    matched. crop: scene points farther than the part's radius plus this from the estimate are
    not matched. leg_twists: initial turns of a leg about its axis (over its quarter-turn
    symmetry). base_headings: initial headings of a contact's base part (all around).
    max_shift: a refined position farther than this from the encoder's (and from the pose
    tracked from the previous step, when there is one) keeps the encoder's.
    min_inliers: a fit explaining fewer scene points keeps the encoder's estimate.
    parts / contacts: refine the queried part / the contact point.

    **Rig options** (all off by default, so the refinement of synthetic clouds is unchanged;
    :func:`rig_refine_config` turns them on for clouds from the four static depth cameras):

    viewpoints: ``(V, 3)`` world camera centres (m). A scene point matched to a patch of the
    mesh that faces away from every camera (``n . (c - p) <= view_cos * |c - p|``) does not
    count: a depth camera never sees such a face, so no scene point can lie on it. Without
    this the fit may explain the upturned tabletop's thin top plate (seen from above) with
    the plate's underside, which rests on the table and is never seen — 6.4 mm too high —,
    because a rendered cloud lacks the underside's points that pin the fit in a synthetic one.
    view_cos: the grazing limit of that test (cosine).
    wide_offsets: ``(K,)`` world x and y offsets (m) of a grid of ``K x K`` extra starts for
    the tabletop (as the queried part, and as a contact's base part), for the encoder's
    estimate of a tabletop seen from one side only can be centimetres off. wide_headings:
    headings per symmetric sector of the tabletop tried at each offset (the encoder's heading
    is always one). wide_max_shift: the ``max_shift`` of those fits. wide_keep: starts kept
    after the first iterations (the others stop there). wide_rest: each wide start is also tried
    lying on the table (``z = 0``, the plane the rig removes), for the encoder's height of a
    tabletop seen from above can be a centimetre off, and from too high the fit of an upturned
    tabletop stalls (with ``viewpoints``) or seats its underside on the top plate (without).
    held_offsets: distances (m) along the tool's approach axis of extra starts for a leg held
    in the gripper — axis along the approach, the ``leg_twists`` turns about it —, in the
    ``held_skills`` and when the fingers stand at least ``held_min_width`` apart (closed on
    something); a fit from them is accepted within ``max_shift`` of them. The encoder's
    estimate of a held leg on rendered clouds is often more than ``max_shift`` off.
    hand_track: track a held leg in the tool frame. While the fingers stand between
    ``held_min_width`` and ``held_max_width`` apart (closed on the leg), the leg's last fitted
    pose is kept relative to the tool; in the ``held_skills`` that pose, carried along by the
    end-effector's measured motion (proprioception), is the only start of the fit, a fit more
    than ``hand_shift`` from it is rejected, and a rejected fit keeps the carried pose instead of
    the encoder's estimate (the leg moves with the hand; the fingers hide much of it, so a rig's
    fit of it alone often fails or latches on the fingers' neighbours). Opening the fingers
    drops the track. Needs ``prior`` with the ``part_hand_*`` keys (``QdpPolicy`` keeps them).
    """

    voxel: float = 0.001
    margin: float = 0.012
    radii: tuple[float, ...] = DEFAULT_RADII
    self_filter: float = 0.0025
    base_filter: float = 0.0
    crop: float = 0.02
    leg_twists: int = 4
    base_headings: int = 36
    max_shift: float = 0.02
    min_inliers: int = 20
    parts: bool = True
    contacts: bool = True
    skills: tuple[str, ...] = field(default=SKILL_NAMES)
    viewpoints: tuple[tuple[float, float, float], ...] | None = None
    view_cos: float = 0.0
    wide_offsets: tuple[float, ...] = ()
    wide_headings: int = 1
    wide_max_shift: float = 0.08
    wide_keep: int = 8
    wide_rest: bool = False
    held_offsets: tuple[float, ...] = ()
    held_skills: tuple[str, ...] = ("insert", "screw")
    held_min_width: float = 0.01
    held_max_width: float = 0.06
    hand_track: bool = False
    hand_shift: float = 0.006


POSE_REFINE = ("icp", "icp-rig")


def static_camera_centres() -> tuple[tuple[float, float, float], ...]:
    """World centres (m) of the scene's four static depth cameras (``front``, ``rear``,
    ``left``, ``right``, as :mod:`qdp.sim.scene` places them; on a real rig: the calibrated
    ``cam_to_world`` translations)."""
    return tuple(tuple(float(v) for v in c.pos) for c in DEFAULT_CAMERAS)


def rig_refine_config(viewpoints=None, **overrides) -> RefineConfig:
    """The refinement for clouds from static depth cameras (:class:`RefineConfig`'s rig options
    on): only faces the cameras can see are matched (``viewpoints``, default
    :func:`static_camera_centres`), the tabletop is searched from a 5 x 5 grid of starts 15 mm
    apart, three headings per quarter turn each, at the encoder's height and lying on the
    table, and a leg held in the gripper also from starts in the fingers (``held_offsets``), then
    tracked in the tool frame (``hand_track``)."""
    vp = static_camera_centres() if viewpoints is None else tuple(tuple(float(x) for x in v) for v in viewpoints)
    kw = dict(viewpoints=vp, wide_offsets=(-0.03, -0.015, 0.0, 0.015, 0.03), wide_headings=3, wide_rest=True,
              held_offsets=(0.01, 0.02, 0.03), hand_track=True)
    kw.update(overrides)
    return RefineConfig(**kw)


def refine_config(name: str | None) -> RefineConfig | None:
    """The refinement a ``pose_refine`` setting names (``"icp"``: :class:`RefineConfig`'s
    defaults; ``"icp-rig"``: :func:`rig_refine_config`, for rendered or real-rig clouds; None
    or ``"none"``: no refinement); anything else is a ``ValueError``."""
    if name is None or name == "none":
        return None
    if name not in POSE_REFINE:
        raise ValueError(f"unknown pose_refine {name!r}; choose {', '.join(POSE_REFINE)} or none")
    return rig_refine_config() if name == "icp-rig" else RefineConfig()


@lru_cache(maxsize=32)
def part_grid(furniture: str, part: str, voxel: float, margin: float) -> SurfaceGrid:
    """The surface grid of a furniture part's nominal mesh (built once, cached on disk)."""
    mesh = part_mesh(furniture, part)

    def build():
        V, F = load_obj(mesh)
        pts, nrm, _ = sample_surface(V, F, CANONICAL_POINTS, np.random.default_rng(1), normals=True)
        return SurfaceGrid.build(pts, voxel, margin, normals=nrm).state_dict()

    key = f"grid_{mesh.stem}_{voxel:.5f}_{margin:.4f}_{_file_tag(mesh)}_v2"
    return SurfaceGrid.from_state_dict(_cached(key, build))


@lru_cache(maxsize=4)
def gripper_grids(robot: str, voxel: float, margin: float) -> tuple[SurfaceGrid, SurfaceGrid, SurfaceGrid, np.ndarray, np.ndarray]:
    """Surface grids of the hand and the two closed fingers in the tool frame, and the fingers'
    opening axes."""
    import hashlib

    geo = gripper_geometry(robot)
    grids = []
    for name in ("hand", "left", "right"):
        pts = getattr(geo, name)
        tag = hashlib.sha1(np.ascontiguousarray(pts).tobytes()).hexdigest()[:10]
        key = f"grid_{robot}_{name}_{voxel:.5f}_{margin:.4f}_{tag}_v1"
        grids.append(SurfaceGrid.from_state_dict(_cached(key, lambda p=pts: SurfaceGrid.build(p, voxel, margin).state_dict())))
    return grids[0], grids[1], grids[2], geo.left_axis, geo.right_axis


def icp_seen(scene: torch.Tensor, grid: SurfaceGrid, R0: torch.Tensor, t0: torch.Tensor, viewpoints: torch.Tensor,
             radii: tuple[float, ...] = DEFAULT_RADII, mask: torch.Tensor | None = None, view_cos: float = 0.0,
             min_inliers: int = 8, damping: float = 1e-3, prune_after: int = 2, keep: int = 2) -> IcpResult:
    """:func:`~qdp.perception.registration.icp_grid` (point-to-plane) that matches scene points
    only to the parts of the surface some camera can see at the hypothesis's pose.

    A match to a model point ``p`` with outward normal ``n`` (both at the current pose) counts
    when ``n . (c - p) > view_cos * |c - p|`` for at least one of the ``viewpoints (V, 3)``
    (world camera centres, m): back faces are never matched (self-occlusion by the part's
    other faces is not modelled). Other arguments and the result as ``icp_grid``'s.
    """
    if grid.normals is None:
        raise ValueError("icp_seen needs a SurfaceGrid built with normals")
    B, N, _ = scene.shape
    allowed = (torch.ones(B, N, dtype=torch.bool, device=scene.device) if mask is None else mask.bool())
    scene, allowed = compact(scene.float(), allowed)
    N = scene.shape[1]
    H = R0.shape[1]
    R = R0.reshape(B * H, 3, 3).float()
    t = t0.reshape(B * H, 3).float()
    cams = torch.as_tensor(viewpoints, dtype=torch.float32, device=scene.device).reshape(-1, 3)

    def expand(h):
        return (scene[:, None].expand(B, h, N, 3).reshape(B * h, N, 3),
                allowed[:, None].expand(B, h, N).reshape(B * h, N))

    x, allow = expand(H)
    inl = torch.zeros(B * H, dtype=torch.long, device=scene.device)
    rms = torch.zeros(B * H, device=scene.device)
    for it, r in enumerate(radii):
        if it == prune_after and H > keep > 0:
            score = (inl.float() - rms / (r + 1e-12) * 1e-3).view(B, H)
            top = score.topk(keep, dim=-1).indices
            b = torch.arange(B, device=scene.device)[:, None]
            R = R.view(B, H, 3, 3)[b, top].reshape(B * keep, 3, 3)
            t = t.view(B, H, 3)[b, top].reshape(B * keep, 3)
            H = keep
            x, allow = expand(H)
        xb = (x - t[:, None]) @ R  # world -> body
        near, nrm, ok = grid.lookup(xb)
        cb = (cams[None] - t[:, None]) @ R  # (BH, V, 3) cameras in the body frame
        ray = cb[:, None] - near[:, :, None]  # (BH, N, V, 3)
        facing = (ray * nrm[:, :, None]).sum(-1) > view_cos * ray.norm(dim=-1)
        d2 = (xb - near).square().sum(-1)
        w = (allow & ok & facing.any(-1) & (d2 <= r * r)).float()
        inl = w.sum(-1).long()
        rms = ((d2 * w).sum(-1) / w.sum(-1).clamp_min(1)).sqrt()
        pw = near @ R.transpose(-1, -2) + t[:, None]
        omega, v = _plane_step(pw, x, nrm @ R.transpose(-1, -2), w, damping)
        dR = rot_about(torch.where(omega.norm(dim=-1, keepdim=True) > 1e-12, omega, torch.ones_like(omega)),
                       omega.norm(dim=-1))
        Rn, tn = dR @ R, (dR @ t[..., None])[..., 0] + v
        good = inl >= min_inliers
        R = torch.where(good[:, None, None], Rn, R)
        t = torch.where(good[:, None], tn, t)
    inl, rms = inl.view(B, H), rms.view(B, H)
    score = inl.float() - rms / (radii[-1] + 1e-12) * 1e-3
    best = score.argmax(-1)
    b = torch.arange(B, device=scene.device)
    return IcpResult(R.view(B, H, 3, 3)[b, best], t.view(B, H, 3)[b, best], inl[b, best], rms[b, best], best)


def _rz(angle: torch.Tensor) -> torch.Tensor:
    return rot_about(_Z.expand(angle.shape + (3,)), angle)


class GeometricRefiner:
    """Refines :meth:`QueryCentricEncoder.estimate` outputs by fitting the parts' meshes.

    Args:
        spec: the furniture (its meshes and contact poses).
        rotation: the estimates' rotation form (``rotinv`` or ``quat``).
        cfg: :class:`RefineConfig`.
        robot: whose hand is removed from the cloud before fitting.
    """

    def __init__(self, spec: FurnitureSpec, rotation: str = "rotinv", cfg: RefineConfig = RefineConfig(),
                 robot: str = "panda"):
        self.spec, self.rotation, self.cfg = spec, rotation, cfg
        self.skills = {int(Skill.parse(s)) for s in cfg.skills}
        self.grids = [part_grid(spec.name, p.name, cfg.voxel, cfg.margin) for p in spec.parts]
        self.radius = [float(np.linalg.norm(canonical_part_points(spec.name, p.name)[0], axis=1).max())
                       for p in spec.parts]
        self.hand, self.left, self.right, self.left_axis, self.right_axis = gripper_grids(robot, cfg.voxel, cfg.margin)
        self.geometry = gripper_geometry(robot)
        self.contact_base = [spec.part_id(c.part) for c in spec.contacts]
        self.contact_local = torch.tensor(np.stack([spec.contact_mouth(j) for j in range(spec.n_contacts)]), dtype=torch.float32)
        self._low_points = [torch.tensor(canonical_part_points(spec.name, p.name)[0][::16], dtype=torch.float32)
                            for p in spec.parts]
        self._cams = None if cfg.viewpoints is None else torch.tensor(cfg.viewpoints, dtype=torch.float32).reshape(-1, 3)

    # ---------------------------------------------------------------- helpers
    def robot_mask(self, points: torch.Tensor, ee_pos: torch.Tensor, ee_quat: torch.Tensor,
                   width: torch.Tensor) -> torch.Tensor:
        """``(B, N)`` True for points farther than ``self_filter`` from the hand and fingers."""
        Re = torch.as_tensor(quat_to_mat(ee_quat.double().cpu().numpy()), dtype=torch.float32, device=points.device)
        local = (points - ee_pos[:, None].float()) @ Re  # tool frame
        keep = torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
        r2 = self.cfg.self_filter ** 2
        w = width.float().clamp_min(0)[:, None, None]
        for kind, grid, shift in (("hand", self.hand, None), ("left", self.left, self.left_axis),
                                  ("right", self.right, self.right_axis)):
            if shift is None:
                x = local
            elif self.geometry.finger_offsets is None:
                x = local - 0.5 * w * torch.as_tensor(shift, dtype=torch.float32, device=points.device)
            else:  # a linkage gripper's fingers: their tabulated translation
                x = local - self.geometry.finger_offsets_torch(kind, w[:, 0, 0])[:, None]
            near, _, ok = grid.lookup(x)
            keep &= ~(ok & ((x - near).square().sum(-1) <= r2))
        return keep

    def _initial_rotations(self, part: int, rot: torch.Tensor) -> torch.Tensor:
        """``rot (B, rot_dim)`` estimate -> ``(B, H, 3, 3)`` initial body-to-world rotations."""
        p = self.spec.parts[part]
        B = rot.shape[0]
        if self.rotation == "quat":
            R = torch.as_tensor(quat_to_mat(rot.double().cpu().numpy()), dtype=torch.float32)
            base = R
        elif p.kind == PartKind.TABLETOP:
            psi = torch.atan2(rot[:, 1], rot[:, 0]).float() / p.symmetry
            base = _rz(psi) @ _RX90
        else:
            rv = torch.cat([rot[:, :2].float(), torch.zeros(B, 1)], -1)
            ang = rv.norm(dim=-1)
            S = rot_about(torch.where(ang[:, None] > 1e-9, rv, _Z.expand(B, 3)), ang)
            base = S @ _RX90
        if p.kind != PartKind.LEG or self.cfg.leg_twists <= 1:
            return base[:, None]
        phis = torch.arange(self.cfg.leg_twists, dtype=torch.float32) * (2 * np.pi / p.symmetry / self.cfg.leg_twists)
        twist = rot_about(torch.tensor([0.0, 1.0, 0.0]).expand(len(phis), 3), phis)  # about the body y axis
        return base[:, None] @ twist[None]

    def _fit(self, pts, grid, R0, t0, mask, keep: int = 2) -> IcpResult:
        """One batched fit: visibility-aware when ``viewpoints`` are set."""
        cfg = self.cfg
        if cfg.viewpoints is not None:
            return icp_seen(pts, grid, R0.contiguous(), t0.contiguous(), self._cams, cfg.radii, mask,
                            view_cos=cfg.view_cos, keep=keep)
        return icp_grid(pts, grid, R0.contiguous(), t0.contiguous(), cfg.radii, mask, keep=keep)

    def _reach(self) -> float:
        """How much farther than the encoder's estimate the wide search looks (m)."""
        return float(np.abs(np.asarray(self.cfg.wide_offsets)).max() * np.sqrt(2)) if self.cfg.wide_offsets else 0.0

    def _wide(self, part: int) -> bool:
        return bool(self.cfg.wide_offsets) and self.spec.parts[part].kind == PartKind.TABLETOP

    def _offsets(self) -> torch.Tensor:
        """``(K*K, 3)`` world offsets of the wide search (x, y grid; z 0)."""
        o = torch.tensor(self.cfg.wide_offsets, dtype=torch.float32)
        gx, gy = torch.meshgrid(o, o, indexing="ij")
        return torch.stack([gx.reshape(-1), gy.reshape(-1), torch.zeros(gx.numel())], -1)

    def _with_rest(self, part: int, R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``R (b, H, 3, 3)``, ``t (b, H, 3)`` and, with ``wide_rest``, the same starts lowered
        (or raised) to lie on the table: ``(b, 2H, ...)``."""
        if not self.cfg.wide_rest:
            return R, t
        low = torch.einsum("bhij,kj->bhki", R, self._low_points[part])[..., 2].min(-1).values  # (b, H)
        rest = t.clone()
        rest[..., 2] = -low
        return torch.cat([R, R], 1), torch.cat([t, rest], 1)

    def _wide_starts(self, part: int, R0: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The tabletop's wide starts round the encoder's ``R0 (b, 1, 3, 3)``, ``c (b, 3)``:
        headings (``wide_headings`` per symmetric sector from the encoder's) x the offsets grid."""
        n = self.spec.parts[part].symmetry
        k = max(int(self.cfg.wide_headings), 1)
        turns = _rz(torch.arange(k, dtype=torch.float32) * (2 * np.pi / n / k))  # (k, 3, 3)
        off = self._offsets()  # (M, 3)
        R = (turns[None] @ R0[:, :1]).repeat_interleave(len(off), 1)  # (b, k*M, 3, 3)
        t = (c[:, None, None] + off[None, None]).expand(-1, k, -1, -1).reshape(len(c), k * len(off), 3)
        return self._with_rest(part, R, t)

    def _held_starts(self, part, bs, q, ee_pos, ee_quat, width):
        """``(hold (b,), R (b, H, 3, 3), t (b, H, 3))`` starts of a leg held in the gripper
        (:class:`RefineConfig` ``held_offsets``), or None when off or not a leg."""
        cfg = self.cfg
        if not cfg.held_offsets or self.spec.parts[part].kind != PartKind.LEG:
            return None
        hold = self._in_held_skill(q[bs, 0]) & \
            (width[bs].float().cpu() >= cfg.held_min_width)
        Re = torch.as_tensor(quat_to_mat(ee_quat[bs].double().cpu().numpy()), dtype=torch.float32).reshape(-1, 3, 3)
        # leg body y (its axis) along -tool z, body x along tool x
        leg_in_tool = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
        k = max(cfg.leg_twists, 1)
        phis = torch.arange(k, dtype=torch.float32) * (2 * np.pi / self.spec.parts[part].symmetry / k)
        twist = rot_about(torch.tensor([0.0, 1.0, 0.0]).expand(k, 3), phis)
        d = torch.tensor(cfg.held_offsets, dtype=torch.float32)
        R = (Re[:, None] @ (leg_in_tool @ twist)[None])  # (b, k, 3, 3)
        t = ee_pos[bs].float().cpu()[:, None] + d[None, :, None] * Re[:, None, :, 2]  # (b, D, 3)
        R = R[:, None].expand(-1, len(d), -1, -1, -1).reshape(len(bs), len(d) * k, 3, 3)
        t = t[:, :, None].expand(-1, -1, k, -1).reshape(len(bs), len(d) * k, 3)
        return hold, R, t

    def _in_held_skill(self, skills: torch.Tensor) -> torch.Tensor:
        """``(b,)`` True where the query's skill is one of ``held_skills`` (a leg in the fingers)."""
        held = {int(Skill.parse(k)) for k in self.cfg.held_skills}
        return torch.tensor([int(k) in held for k in skills.tolist()], dtype=torch.bool)

    def _holding(self, width: torch.Tensor) -> torch.Tensor:
        """``(B,)`` True where the fingers are closed on something (a held leg), by their opening."""
        w = width.float().cpu().reshape(-1)
        return (w >= self.cfg.held_min_width) & (w <= self.cfg.held_max_width)

    def _hand_prediction(self, part, rows, q, ee_pos, ee_quat, width, prior):
        """``(use (b,), R (b, 3, 3), t (b, 3))``: the leg's pose in the tool frame at the last
        step (``prior`` ``part_hand_*``) carried to the tool's pose now, for the ``rows`` holding
        it in a held skill (``use``); None when ``hand_track`` is off or there is nothing to carry."""
        cfg = self.cfg
        if (not cfg.hand_track or prior is None or "part_hand_ok" not in prior
                or self.spec.parts[part].kind != PartKind.LEG):
            return None
        use = prior["part_hand_ok"][rows].bool().cpu() & self._holding(width)[rows] & self._in_held_skill(q[rows, 0])
        if not use.any():
            return None
        Re = torch.as_tensor(quat_to_mat(ee_quat[rows].double().cpu().numpy()), dtype=torch.float32).reshape(-1, 3, 3)
        R = Re @ prior["part_hand_R"][rows].float().cpu()
        t = ee_pos[rows].float().cpu() + (Re @ prior["part_hand_t"][rows].float().cpu()[..., None])[..., 0]
        return use, R, t

    def _refine_in_hand(self, part, bs, R0, t0, pts, free, out, info) -> None:
        """Fit the held leg of rows ``bs`` from its carried pose ``R0 (b, 3, 3)``, ``t0 (b, 3)``
        alone; a fit more than ``hand_shift`` from it, or explaining too few points, keeps it."""
        cfg = self.cfg
        mask = free[bs] & ((pts[bs] - t0[:, None]).norm(dim=-1) <= self.radius[part] + cfg.crop)
        res = self._fit(pts[bs], self.grids[part], R0[:, None], t0[:, None], mask, keep=0)
        ok = (res.inliers >= cfg.min_inliers) & ((res.t - t0).norm(dim=-1) <= cfg.hand_shift)
        R = torch.where(ok[:, None, None], res.R, R0)
        t = torch.where(ok[:, None], res.t, t0)
        out["part_pos"][bs] = t.to(out["part_pos"].dtype)
        out["part_rot"][bs] = torch.as_tensor(self._features(part, R.double().numpy()), dtype=out["part_rot"].dtype)
        info["part_ok"][bs], info["part_inliers"][bs] = ok, res.inliers
        info["part_R"][bs], info["part_t"][bs] = R, t
        info["part_in_hand"][bs] = True

    def _features(self, part: int, R: np.ndarray) -> np.ndarray:
        """``(B, 3, 3)`` -> rotation features ``(B, rot_dim)`` in the estimates' form."""
        if self.rotation == "quat":
            return np.stack([mat_to_quat(r) for r in R])
        if self.spec.parts[part].kind == PartKind.TABLETOP:
            return folded_heading(R, self.spec.parts[part].symmetry)
        return leg_swing(R)

    # ----------------------------------------------------------------- refine
    @torch.no_grad()
    def refine(self, points: torch.Tensor, ee_pos: torch.Tensor, ee_quat: torch.Tensor, width: torch.Tensor,
               query: torch.Tensor, est: dict[str, torch.Tensor],
               prior: dict[str, torch.Tensor] | None = None) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Refine ``est`` (``part_pos (B, 3)``, ``part_rot (B, r)``, ``contact_pos (B, 3)``; m).

        Args:
            points: ``(B, N, 3)`` world m; ee_pos ``(B, 3)``, ee_quat ``(B, 4)`` wxyz, width ``(B,)`` m;
                query ``(B, 3)`` long.
            prior: the poses fitted at the previous control step (``info`` of that call:
                ``part_R (B, 3, 3)``, ``part_t (B, 3)``, ``part_ok (B,)``, and ``base_*`` likewise),
                tried as one more start: parts move little between steps, so tracking them holds
                the fit when the encoder's estimate jumps by more than the fit can pull in;
                ``contact_pos (B, 3)``, ``contact_ok (B,)``: the hole tracked, which picks the
                queried hole among the base part's symmetric copies.

            ``part_hand_R (B, 3, 3)``, ``part_hand_t (B, 3)``, ``part_hand_ok (B,)``: the part's pose in
                the tool frame at the previous step (``hand_track``).

        Returns the refined estimates (same keys and shapes) and ``info``: ``part_ok``,
        ``contact_ok (B,)`` bool (the fit was accepted), ``part_inliers``, ``contact_inliers (B,)``,
        and the fitted poses ``part_R``, ``part_t``, ``base_R``, ``base_t`` (a ``prior`` for the
        next step; ``base_ok`` = ``contact_ok``); ``part_in_hand (B,)``: the part was tracked in
        the tool frame (``part_R``, ``part_t`` are then the fit or, rejected, the carried pose) and
        ``part_hand_*`` (the next step's prior).
        """
        cfg = self.cfg
        pts = points.float().cpu()
        B = pts.shape[0]
        q = query.long().cpu()
        out = {k: v.clone().cpu() for k, v in est.items()}
        eye = torch.eye(3).expand(B, 3, 3).clone()
        info = {"part_ok": torch.zeros(B, dtype=torch.bool), "contact_ok": torch.zeros(B, dtype=torch.bool),
                "part_inliers": torch.zeros(B, dtype=torch.long), "contact_inliers": torch.zeros(B, dtype=torch.long),
                "part_R": eye.clone(), "part_t": torch.zeros(B, 3), "base_R": eye.clone(), "base_t": torch.zeros(B, 3),
                "part_in_hand": torch.zeros(B, dtype=torch.bool)}
        active = torch.tensor([int(s) in self.skills for s in q[:, 0].tolist()])
        if not active.any():
            info["base_ok"] = info["contact_ok"]
            info["contact_pos"] = out["contact_pos"]
            self._hand_frame(info, ee_pos, ee_quat, width)
            return out, info

        def tracked(kind, rows):
            """``(has (b,), R (b, 3, 3), t (b, 3))`` of the previous step's fits of ``rows``."""
            if prior is None or kind + "_ok" not in prior:
                return torch.zeros(len(rows), dtype=torch.bool), None, None
            return prior[kind + "_ok"][rows].bool(), prior[kind + "_R"][rows].float(), prior[kind + "_t"][rows].float()

        def split(rows, has):
            """Rows with a tracked fit and rows without: the first start from it alone, the
            others from the encoder's estimate (several starts)."""
            return [(g, flag) for g, flag in ((rows[has], True), (rows[~has], False)) if len(g)]

        free = self.robot_mask(pts, ee_pos.cpu(), ee_quat.cpu(), width.cpu())
        if cfg.contacts:
            has_c = active & (q[:, 2] >= 0)
            for j in q[has_c, 2].unique().tolist():
                rows = torch.nonzero(has_c & (q[:, 2] == j))[:, 0]
                base = self.contact_base[j]
                hb, Rb, tb = tracked("base", rows)
                for bs, is_tracked in split(rows, hb):
                    c = out["contact_pos"][bs].float()
                    if is_tracked:
                        R0, t0 = Rb[hb][:, None], tb[hb][:, None]
                        # the hole tracked (which of the base part's symmetric copies is the queried one)
                        ht = prior["contact_ok"][bs].bool() if "contact_ok" in prior else torch.zeros(len(bs), dtype=torch.bool)
                        tp = R0[:, 0] @ self.contact_local[j] + t0[:, 0]
                        if ht.any():
                            tp = torch.where(ht[:, None], prior["contact_pos"][bs].float(), tp)
                        centre = tp
                    else:
                        H = max(cfg.base_headings, 1)
                        psi = torch.arange(H, dtype=torch.float32) * (2 * np.pi / H)
                        R0 = (_rz(psi) @ _RX90)[None].expand(len(bs), H, 3, 3)
                        t0 = c[:, None] - R0 @ self.contact_local[j]
                        if self._wide(base):  # the same headings with the hole at each offset
                            off = self._offsets()
                            t0 = (t0[:, None] + off[None, :, None]).reshape(len(bs), len(off) * H, 3)
                            R0 = R0[:, None].expand(-1, len(off), -1, -1, -1).reshape(len(bs), len(off) * H, 3, 3)
                            R0, t0 = self._with_rest(base, R0, t0)
                        tp = centre = c
                    reach = 2 * self.radius[base] + cfg.crop + (self._reach() if self._wide(base) and not is_tracked else 0.0)
                    mask = free[bs] & ((pts[bs] - centre[:, None]).norm(dim=-1) <= reach)
                    res = self._fit(pts[bs], self.grids[base], R0, t0, mask,
                                    keep=max(cfg.wide_keep, 2) if self._wide(base) else 2)
                    n = self.spec.parts[base].symmetry
                    turns = rot_about(torch.tensor([0.0, 1.0, 0.0]).expand(n, 3), torch.arange(n) * (2 * np.pi / n))
                    cands = res.t[:, None] + torch.einsum("bij,nj->bni", res.R, turns @ self.contact_local[j])
                    # the queried hole: the copy nearest the tracked hole, else the encoder's estimate
                    cj = cands[torch.arange(len(bs)), (cands - tp[:, None]).norm(dim=-1).argmin(-1)]
                    shift = cfg.wide_max_shift if self._wide(base) else cfg.max_shift
                    ok = (res.inliers >= cfg.min_inliers) & (((cj - c).norm(dim=-1) <= shift)
                                                             | ((cj - tp).norm(dim=-1) <= cfg.max_shift))
                    out["contact_pos"][bs] = torch.where(ok[:, None], cj.to(out["contact_pos"].dtype), out["contact_pos"][bs])
                    info["contact_ok"][bs], info["contact_inliers"][bs] = ok, res.inliers
                    info["base_R"][bs], info["base_t"][bs] = res.R, res.t
                    if cfg.base_filter > 0 and ok.any():
                        xb = (pts[bs] - res.t[:, None]) @ res.R
                        near, _, valid = self.grids[base].lookup(xb)
                        on_base = valid & ((xb - near).square().sum(-1) <= cfg.base_filter ** 2) & ok[:, None]
                        on_base &= (q[bs, 1] != base)[:, None]
                        free[bs] &= ~on_base
        if cfg.parts:
            for part in q[active, 1].unique().tolist():
                rows = torch.nonzero(active & (q[:, 1] == part))[:, 0]
                hand = self._hand_prediction(part, rows, q, ee_pos, ee_quat, width, prior)
                if hand is not None:  # held legs tracked in the tool frame; the others as below
                    use, Rh, th = hand
                    self._refine_in_hand(part, rows[use], Rh[use], th[use], pts, free, out, info)
                    rows = rows[~use]
                    if not len(rows):
                        continue
                hp, Rp, tpp = tracked("part", rows)
                for bs, is_tracked in split(rows, hp):
                    c = out["part_pos"][bs].float()
                    R0 = self._initial_rotations(part, out["part_rot"][bs])
                    t0 = c[:, None].expand(-1, R0.shape[1], 3)
                    if is_tracked:  # the tracked pose first, then the encoder's starts
                        # (a screwed leg turns between steps: the encoder's turns cover that)
                        R0 = torch.cat([Rp[hp][:, None], R0], 1)
                        t0 = torch.cat([tpp[hp][:, None], t0], 1)
                    tp = t0[:, 0]
                    held = self._held_starts(part, bs, q, ee_pos, ee_quat, width)
                    if held is not None:
                        hold, Rh, th = held
                        # rows not holding start from the encoder's pose twice instead
                        Rh = torch.where(hold[:, None, None, None], Rh, R0[:, -1:].expand_as(Rh))
                        th_ = torch.where(hold[:, None, None], th, t0[:, -1:].expand_as(th))
                        R0, t0 = torch.cat([R0, Rh], 1), torch.cat([t0, th_], 1)
                        tool = th[:, th.shape[1] // 2]
                    wide = self._wide(part) and not is_tracked  # a tracked tabletop moves little
                    reach = self.radius[part] + cfg.crop + (self._reach() if wide else 0.0)
                    if wide:  # the encoder's start first, then the wide grid
                        Rw, tw = self._wide_starts(part, R0[:, -1:], c)
                        R0, t0 = torch.cat([R0, Rw], 1), torch.cat([t0, tw], 1)
                    mask = free[bs] & (((pts[bs] - c[:, None]).norm(dim=-1) <= reach)
                                       | ((pts[bs] - tp[:, None]).norm(dim=-1) <= reach))
                    if held is not None:
                        mask |= free[bs] & hold[:, None] & ((pts[bs] - tool[:, None]).norm(dim=-1) <= reach)
                    # every start runs to the end: a part's few starts are cheap, and scores at the
                    # first, wide radii favour starts that pull in clutter (the tabletop round a peg)
                    res = self._fit(pts[bs], self.grids[part], R0, t0, mask, keep=cfg.wide_keep if wide else 0)
                    shift = cfg.wide_max_shift if wide else cfg.max_shift
                    ok = (res.inliers >= cfg.min_inliers) & (((res.t - c).norm(dim=-1) <= shift)
                                                             | ((res.t - tp).norm(dim=-1) <= cfg.max_shift))
                    if held is not None:
                        near_held = ((res.t[:, None] - th).norm(dim=-1) <= cfg.max_shift).any(-1)
                        ok |= (res.inliers >= cfg.min_inliers) & hold & near_held
                    feats = torch.as_tensor(self._features(part, res.R.double().numpy()), dtype=out["part_rot"].dtype)
                    out["part_pos"][bs] = torch.where(ok[:, None], res.t.to(out["part_pos"].dtype), out["part_pos"][bs])
                    out["part_rot"][bs] = torch.where(ok[:, None], feats, out["part_rot"][bs])
                    info["part_ok"][bs], info["part_inliers"][bs] = ok, res.inliers
                    info["part_R"][bs], info["part_t"][bs] = res.R, res.t
        info["base_ok"] = info["contact_ok"]
        info["contact_pos"] = out["contact_pos"]
        self._hand_frame(info, ee_pos, ee_quat, width)
        return out, info

    def _hand_frame(self, info: dict, ee_pos, ee_quat, width) -> None:
        """Add the part's fitted (or carried) pose in the tool frame to ``info``: ``part_hand_R
        (B, 3, 3)``, ``part_hand_t (B, 3)`` and ``part_hand_ok (B,)`` (a pose to carry: the
        fingers closed on the part, with ``hand_track`` on), the next step's ``prior``."""
        B = info["part_R"].shape[0]
        Re = torch.as_tensor(quat_to_mat(ee_quat.double().cpu().numpy()), dtype=torch.float32).reshape(B, 3, 3)
        info["part_hand_R"] = Re.transpose(1, 2) @ info["part_R"]
        info["part_hand_t"] = (Re.transpose(1, 2) @ (info["part_t"] - ee_pos.float().cpu())[..., None])[..., 0]
        info["part_hand_ok"] = (bool(self.cfg.hand_track) & self._holding(width)
                                & (info["part_ok"] | info["part_in_hand"]))
