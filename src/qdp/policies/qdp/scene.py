"""What the high-level planner may know of the scene, and how the low level's perception gives it.

:class:`SceneView` is the one small object the planner reads instead of the raw observation:
every part's position, every hole's pose, the fixture corner and where the numbers came from.
``SceneView.from_obs(obs)`` reads the simulator's true poses (``source="truth"``: the paper's
simulation protocol, and what the tests and golden records use); :class:`SceneEstimator` makes
one from a world cloud and the robot's proprioception alone (``source="estimate"``: the
deployable path), with the shipped low level's perception:

1. **the query-centric encoder, queried once per part and per hole in one batch**: a stabilize
   query of the tabletop, a grasp query of each leg, an insert query pairing one leg
   (``insert_leg``, default the task's first target leg) with each hole;
2. **optionally the mesh-fitting refiner** (:class:`~qdp.policies.qdp.refine.GeometricRefiner`,
   as ``QdpPolicy(refine=RefineConfig())`` runs it) on the same rows: each part's mesh fitted to
   the cloud from the encoder's estimate (a fit more than ``max_shift`` from it is rejected and
   the encoder's estimate kept), and each hole fitted from its base part's mesh;
3. **a wide search for the tabletop** (``tabletop_search``, on by default with the refiner): the
   encoder's tabletop estimate can be several centimetres off on rendered clouds (it sees only
   one side of the slab), beyond what the refiner accepts, so the tabletop's mesh is also fitted
   from a grid of starts around it (``TabletopSearch``). The tabletop is the one large flat part,
   so the fit explaining the most points is it;
4. **a search for seated legs** (``seated_search``, on by default with the refiner): the encoder
   was trained on legs on the table, in the hand and in a hole being screwed, never asked to
   grasp a leg already assembled, and answers such a grasp query with a place on the table
   (tens of centimetres off; the refiner then rejects its fit). So each hole is looked at
   (``SeatedSearch``): when enough cloud points stand in the leg's volume above the hole's mouth
   and no accepted leg estimate explains them, a leg's mesh is fitted there from the seated pose,
   and the detection goes to a leg whose own fit was rejected (legs are identical: which id is
   a convention, as it is for the encoder). Likewise, with a leg in the hand the encoder answers
   every leg's grasp query with the held leg: legs still without an accepted estimate then go
   to the clusters of cloud points that no fitted part explains (``free_legs``), each fitted with
   the leg's mesh.

Holes (``holes="tabletop"``, the default): hole ``j``'s pose is the estimated tabletop pose
composed with the spec's contact frame ``j`` (its mouth position
:meth:`~qdp.assembly.furniture.FurnitureSpec.contact_mouth` and the frame's rotation; the
encoder gives only positions). The tabletop is four-fold symmetric, so a fit or the encoder's
folded heading ``(cos 4 psi, sin 4 psi)`` gives its heading only up to quarter turns; the
branch taken is the one nearest the fixture corner's heading (``stabilize_target``, rig
configuration). That is how the simulator numbers the holes (the tabletop starts within
45 degrees of that heading at every randomness level), and the holes are round, so the hole's
own turn about its axis means nothing. ``holes="encoder"``: the insert queries' contact
estimates (refined when the refiner is on), rotations as above.

Nothing here reads the simulator: the inputs are a cloud ``(N, 3)`` in the world frame, the
end-effector pose, the gripper opening and the fixture corner.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from qdp.assembly.furniture import FurnitureSpec, PartKind
from qdp.assembly.skills import NO_CONTACT, Query, Skill
from qdp.assembly.transforms import mat_to_quat, quat_to_mat
from qdp.perception.registration import icp_grid
from qdp.policies.qdp.refine import GeometricRefiner, RefineConfig
from qdp.policies.qdp.states import ee_state

SOURCES = ("truth", "estimate")
HOLES = ("tabletop", "encoder")


@dataclass(frozen=True)
class SceneView:
    """The planner's view of the scene (world frame, m; quaternions wxyz).

    Attributes:
        part_pos: ``(P, 3)`` every part's position (its frame's origin), in
            :attr:`FurnitureSpec.parts` order.
        contacts: ``(C, 7)`` every hole's pose: the mouth's position and the frame's orientation.
        stabilize_target: ``(7,)`` the tabletop's pose in the fixture corner (rig configuration:
            a user of the real rig knows it).
        source: ``"truth"`` (the simulator's poses) or ``"estimate"`` (from the cloud).
        part_quat: ``(P, 4)`` orientations when known (truth: exact; estimate: from the fits or
            the encoder's rotation features, a leg's turn about its own axis unknown), else None.
    """

    part_pos: np.ndarray
    contacts: np.ndarray
    stabilize_target: np.ndarray
    source: str = "truth"
    part_quat: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        if self.source not in SOURCES:
            raise ValueError(f"SceneView source must be one of {SOURCES}, got {self.source!r}")
        pp = np.asarray(self.part_pos, dtype=np.float64)
        cc = np.asarray(self.contacts, dtype=np.float64)
        st = np.asarray(self.stabilize_target, dtype=np.float64)
        if pp.ndim != 2 or pp.shape[1] != 3:
            raise ValueError(f"part_pos must be (P, 3) world m, got shape {pp.shape}")
        if cc.ndim != 2 or cc.shape[1] != 7:
            raise ValueError(f"contacts must be (C, 7) hole poses (position, wxyz quaternion), got shape {cc.shape}")
        if st.shape != (7,):
            raise ValueError(f"stabilize_target must be (7,) (position, wxyz quaternion), got shape {st.shape}")
        if not (np.isfinite(pp).all() and np.isfinite(cc).all() and np.isfinite(st).all()):
            raise ValueError("SceneView holds non-finite numbers")
        object.__setattr__(self, "part_pos", pp)
        object.__setattr__(self, "contacts", cc)
        object.__setattr__(self, "stabilize_target", st)
        if self.part_quat is not None:
            pq = np.asarray(self.part_quat, dtype=np.float64)
            if pq.shape != (len(pp), 4):
                raise ValueError(f"part_quat must be ({len(pp)}, 4), got shape {pq.shape}")
            object.__setattr__(self, "part_quat", pq)

    @classmethod
    def from_obs(cls, obs: dict) -> "SceneView":
        """The simulator's truth: ``obs["parts"][:, :3]``, ``obs["contacts"]`` and
        ``obs["stabilize_target"]`` of an :class:`~qdp.sim.env.AssemblyEnv` observation."""
        try:
            parts, contacts, target = obs["parts"], obs["contacts"], obs["stabilize_target"]
        except KeyError as e:
            raise ValueError(f"SceneView.from_obs: the observation lacks {e}; pass an AssemblyEnv observation "
                             "or a SceneView (e.g. SceneEstimator.estimate)") from None
        parts = np.asarray(parts, dtype=np.float64)
        return cls(parts[:, :3], contacts, target, "truth", parts[:, 3:7] if parts.shape[1] >= 7 else None)

    @property
    def n_parts(self) -> int:
        return len(self.part_pos)

    @property
    def n_contacts(self) -> int:
        return len(self.contacts)


@dataclass(frozen=True)
class TabletopSearch:
    """The wide multi-start fit of the tabletop's mesh (m, counts).

    Starts: a ``grid x grid`` square of positions ``step`` apart centred on the encoder's
    estimate (at the estimate's height), each at ``headings`` headings over the quarter turn;
    with ``corner``, the same square around the fixture corner too (the rig's calibrated pose of
    a stabilized tabletop: where the tabletop lies for most of a task, and where the encoder,
    asked with a leg in the hand, is sometimes a decimetre off).
    ``min_inliers``: a fit explaining fewer cloud points keeps the earlier estimate.
    """

    grid: int = 5
    step: float = 0.03
    headings: int = 6
    min_inliers: int = 60
    corner: bool = True

    def __post_init__(self):
        if self.grid < 1 or self.headings < 1 or self.min_inliers < 1:
            raise ValueError(f"TabletopSearch needs grid, headings and min_inliers >= 1, got {self}")
        if self.step <= 0:
            raise ValueError(f"TabletopSearch step must be > 0 m, got {self.step}")


@dataclass(frozen=True)
class SeatedSearch:
    """The search for legs seated in the holes (m, counts).

    A hole is occupied when at least ``min_points`` cloud points (robot removed) lie within
    ``radius`` of its axis and between ``above[0]`` and ``above[1]`` out of its mouth, where only
    a leg standing in it can be. The leg's mesh is then fitted from the seated pose and from 15
    and 30 mm above it (a leg inserted, not yet screwed down); a fit more than ``max_shift`` off
    the hole's axis, or outside that range along it by more, keeps the seated pose. An occupied hole within ``explained``
    of an accepted leg estimate is that leg (e.g. a held leg over the hole).

    ``free_legs``: the points farther than ``surface`` from every fitted part's mesh (and above
    the table) are grouped (single linkage at ``cluster_radius``); a group of at least
    ``min_cluster`` points spanning at most ``max_extent`` is a leg nobody has placed yet.
    """

    min_points: int = 12
    radius: float = 0.02
    above: tuple[float, float] = (0.012, 0.08)
    max_shift: float = 0.012
    explained: float = 0.02
    free_legs: bool = True
    surface: float = 0.006
    cluster_radius: float = 0.015
    min_cluster: int = 10
    max_extent: float = 0.12

    def __post_init__(self):
        if self.min_points < 1 or self.radius <= 0 or not 0 <= self.above[0] < self.above[1]:
            raise ValueError(f"SeatedSearch needs min_points >= 1, radius > 0 and 0 <= above[0] < above[1], got {self}")


def _heading(R: np.ndarray) -> float:
    """Heading (rad) of a body frame's *x* axis in the world plane."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def _turn_about_y(k: int, n: int) -> np.ndarray:
    a = 2 * np.pi * k / n
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


_RX90 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # a flat part: body y -> world z


class SceneEstimator:
    """Every part's position and every hole's pose from one cloud (module docstring).

    Args:
        encoder: the query-centric encoder (:class:`~qdp.policies.qdp.encoder.QueryCentricEncoder`).
        spec: the furniture.
        rotation: the encoder's rotation form (``rotinv`` or ``quat``).
        refiner: a :class:`~qdp.policies.qdp.refine.GeometricRefiner`, or None for the encoder's
            estimates as they are.
        holes: ``"tabletop"`` (holes from the estimated tabletop pose and the spec's contact
            frames) or ``"encoder"`` (the insert queries' contact estimates).
        tabletop_search: a :class:`TabletopSearch`, or None; default: one when there is a refiner.
        seated_search: a :class:`SeatedSearch`, or None; default: one when there is a refiner.
        insert_leg: name of the leg the insert queries pair with each hole (default the task's
            first target leg).
        device: torch device of the encoder.

    Build it from a loaded policy with :meth:`from_policy` (one set of weights for both levels).
    """

    def __init__(self, encoder, spec: FurnitureSpec, rotation: str = "rotinv", refiner=None, holes: str = "tabletop",
                 tabletop_search: TabletopSearch | None | str = "auto", insert_leg: str | None = None,
                 device: str = "cpu", seated_search: SeatedSearch | None | str = "auto"):
        if encoder is None:
            raise ValueError("SceneEstimator needs the query-centric encoder (QDP-A, on true states, has none)")
        if holes not in HOLES:
            raise ValueError(f"holes must be one of {HOLES}, got {holes!r}")
        n = encoder.net
        if (n.n_parts, n.n_contacts) != (spec.n_parts, spec.n_contacts):
            raise ValueError(f"encoder was trained for {n.n_parts} parts / {n.n_contacts} contacts, "
                             f"{spec.name} has {spec.n_parts} / {spec.n_contacts}")
        if encoder.cfg.rotation != rotation:
            raise ValueError(f"encoder rotation form {encoder.cfg.rotation!r} != {rotation!r}")
        self.encoder, self.spec, self.rotation, self.refiner = encoder, spec, rotation, refiner
        self.holes = holes
        if tabletop_search == "auto":
            tabletop_search = TabletopSearch() if refiner is not None else None
        if tabletop_search is not None and not isinstance(tabletop_search, TabletopSearch):
            raise TypeError(f"tabletop_search must be a TabletopSearch, None or 'auto', got {tabletop_search!r}")
        self.search = tabletop_search
        if seated_search == "auto":
            seated_search = SeatedSearch() if refiner is not None else None
        if seated_search is not None and not isinstance(seated_search, SeatedSearch):
            raise TypeError(f"seated_search must be a SeatedSearch, None or 'auto', got {seated_search!r}")
        self.seated = seated_search
        self.device = device
        self.base = spec.part_id(spec.base)
        if spec.parts[self.base].kind != PartKind.TABLETOP:
            raise ValueError(f"{spec.name}: SceneEstimator expects the base part to be a tabletop")
        leg = insert_leg if insert_leg is not None else spec.targets[0]
        self.insert_leg = spec.part_id(leg)
        if self.insert_leg == self.base:
            raise ValueError(f"insert_leg must be a leg, not the base part {spec.base!r}")
        self.queries = self._queries()
        self.last_info: dict = {}

    @classmethod
    def from_policy(cls, policy, refine: bool | None = None, **kw) -> "SceneEstimator":
        """From a loaded :class:`~qdp.policies.qdp.runtime.QdpPolicy`: its ``encoder``, ``spec``,
        ``rotation`` and ``refiner``. ``refine``: None uses the policy's refiner as it is
        (none when the policy has none), False none, True the policy's or, when it has none, one
        with :class:`~qdp.policies.qdp.refine.RefineConfig`'s defaults."""
        if getattr(policy, "encoder", None) is None:
            raise ValueError("SceneEstimator.from_policy needs a QdpPolicy with an encoder (not QDP-A)")
        refiner = policy.refiner
        if refine is False:
            refiner = None
        elif refine is True and refiner is None:
            refiner = GeometricRefiner(policy.spec, policy.rotation, RefineConfig(), robot=getattr(policy, "robot", "panda"))
        return cls(policy.encoder, policy.spec, policy.rotation, refiner, device=str(policy.device), **kw)

    def _queries(self) -> list[Query]:
        """One row per part (stabilize the tabletop, grasp a leg), then one per hole (insert)."""
        qs = [Query(Skill.STABILIZE if i == self.base else Skill.GRASP, i, NO_CONTACT) for i in range(self.spec.n_parts)]
        qs += [Query(Skill.INSERT, self.insert_leg, j) for j in range(self.spec.n_contacts)]
        return qs

    # ---------------------------------------------------------------- estimate
    def estimate(self, points: np.ndarray, ee_pos: np.ndarray, ee_quat: np.ndarray, gripper_width,
                 stabilize_target: np.ndarray) -> SceneView:
        """A :class:`SceneView` with ``source="estimate"``.

        Args:
            points: ``(N, 3)`` float32 world cloud, m (the encoder's ``cfg.n_points`` points,
                and with the work table removed when the encoder was trained without it,
                ``cfg.table``).
            ee_pos: ``(3,)`` m; ee_quat: ``(4,)`` wxyz; gripper_width: m (scalar or ``(1,)``).
            stabilize_target: ``(7,)`` the fixture corner's tabletop pose (rig configuration).

        Sets :attr:`last_info`: the encoder's raw rows, which fits were accepted, and the
        tabletop search's result.
        """
        import torch

        pts = np.asarray(points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise ValueError(f"points must be a non-empty (N, 3) world cloud, got shape {pts.shape}")
        ee_pos = np.asarray(ee_pos, dtype=np.float64).reshape(-1)
        ee_quat = np.asarray(ee_quat, dtype=np.float64).reshape(-1)
        width = max(float(np.asarray(gripper_width, dtype=np.float64).reshape(-1)[0]), 0.0)
        if ee_pos.shape != (3,) or ee_quat.shape != (4,):
            raise ValueError(f"ee_pos must be (3,) and ee_quat (4,), got {ee_pos.shape}, {ee_quat.shape}")
        target = np.asarray(stabilize_target, dtype=np.float64).reshape(-1)
        if target.shape != (7,):
            raise ValueError(f"stabilize_target must be (7,), got {target.shape}")
        B = len(self.queries)
        qa = torch.as_tensor(np.stack([q.as_array() for q in self.queries]))
        P = torch.from_numpy(pts)[None].expand(B, -1, -1).contiguous()
        ee = torch.as_tensor(ee_state(ee_pos, ee_quat, np.array([width])), dtype=torch.float32)[None].expand(B, -1)
        dev = torch.device(self.device)
        raw = self.encoder.estimate(P.to(dev), ee.to(dev), qa.to(dev))
        raw = {k: v.detach().cpu() for k, v in raw.items()}
        out, info = raw, None
        top_R = None
        if self.refiner is not None:
            out, info = self.refiner.refine(P, torch.as_tensor(ee_pos)[None].expand(B, 3),
                                            torch.as_tensor(ee_quat)[None].expand(B, 4), torch.full((B,), width),
                                            qa, raw)
            if bool(info["part_ok"][self.base]):
                top_R = info["part_R"][self.base].double().numpy()
        est = {k: v.double().numpy() for k, v in out.items()}
        nP = self.spec.n_parts
        part_pos = est["part_pos"][:nP].copy()
        search = None
        if self.search is not None:
            search = self._search_tabletop(P[0], ee_pos, ee_quat, width, part_pos[self.base], top_R,
                                           target[:3] if self.search.corner else None)
            if search["ok"]:
                part_pos[self.base], top_R = search["t"], search["R"]
        tq = quat_to_mat(target[3:7])
        if top_R is None:  # the encoder's rotation features alone
            top_R = self._rotation_from_features(self.base, est["part_rot"][self.base])
        top_R = self._nearest_branch(top_R, _heading(tq))
        contacts = np.zeros((self.spec.n_contacts, 7))
        for j, c in enumerate(self.spec.contacts):
            if self.spec.part_id(c.part) != self.base:
                raise ValueError(f"{self.spec.name}: hole {c.name} is not on the tabletop")
            Rj = top_R @ c.pose[:3, :3]
            if self.holes == "tabletop":
                contacts[j, :3] = part_pos[self.base] + top_R @ self.spec.contact_mouth(j)
            else:
                contacts[j, :3] = est["contact_pos"][nP + j]
            contacts[j, 3:] = mat_to_quat(Rj)
        quats = np.stack([mat_to_quat(top_R) if i == self.base else
                          mat_to_quat(self._rotation_from_features(i, est["part_rot"][i])) for i in range(nP)])
        seated = None
        if self.seated is not None:
            ok = np.ones(nP, dtype=bool) if info is None else info["part_ok"][:nP].numpy().astype(bool)
            seated = self._search_seated(P[0], ee_pos, ee_quat, width, part_pos, quats, ok, top_R, contacts,
                                         raw["part_pos"][:nP].double().numpy())
        self.last_info = {"encoder": {k: v.double().numpy() for k, v in raw.items()}, "refined": est,
                          "part_fit_ok": None if info is None else info["part_ok"][:nP].numpy().copy(),
                          "contact_fit_ok": None if info is None else info["contact_ok"][nP:].numpy().copy(),
                          "tabletop_search": search, "seated_search": seated, "queries": list(self.queries)}
        return SceneView(part_pos, contacts, target, "estimate", quats)

    def _rotation_from_features(self, part: int, rot: np.ndarray) -> np.ndarray:
        """Body-to-world rotation ``(3, 3)`` from a part's rotation features (a leg's twist about
        its own axis, which they drop, taken as zero)."""
        if self.rotation == "quat":
            return quat_to_mat(np.asarray(rot, dtype=np.float64))
        p = self.spec.parts[part]
        if p.kind == PartKind.TABLETOP:
            psi = np.arctan2(rot[1], rot[0]) / p.symmetry
            c, s = np.cos(psi), np.sin(psi)
            return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ _RX90
        v = np.array([rot[0], rot[1], 0.0])
        th = float(np.linalg.norm(v))
        if th < 1e-12:
            S = np.eye(3)
        else:
            k = v / th
            K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            S = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
        return S @ _RX90

    def _nearest_branch(self, R: np.ndarray, heading: float) -> np.ndarray:
        """Of the tabletop's symmetric copies ``R @ turn_y(k)``, the one whose heading is
        nearest ``heading`` (rad)."""
        n = self.spec.parts[self.base].symmetry
        cands = [R @ _turn_about_y(k, n) for k in range(n)]
        return min(cands, key=lambda C: abs(_wrap(_heading(C) - heading)))

    def _search_seated(self, points, ee_pos, ee_quat, width: float, part_pos: np.ndarray, quats: np.ndarray,
                       ok: np.ndarray, top_R: np.ndarray, contacts: np.ndarray, enc_pos: np.ndarray) -> dict:
        """Legs seated in the holes (:class:`SeatedSearch`); updates ``part_pos`` and ``quats``
        of the legs it places, in place. Legs whose fit was rejected are spare, and so are all
        but one of legs estimated on one another (closer than ``explained``: two queries answered
        with one leg), the one kept being the leg whose encoder estimate is nearest the fit."""
        import torch

        s, ref = self.seated, self.refiner
        pts = points.float()[None]
        free = ref.robot_mask(pts, torch.as_tensor(ee_pos)[None], torch.as_tensor(ee_quat)[None],
                              torch.tensor([width]))[0].numpy()
        X = points.double().numpy()[free]
        legs = [i for i in range(self.spec.n_parts) if i != self.base]
        ok = ok.copy()
        for a in legs:
            for b in legs:
                if a < b and ok[a] and ok[b] and np.linalg.norm(part_pos[a] - part_pos[b]) < s.explained:
                    worse = max((a, b), key=lambda i: float(np.linalg.norm(enc_pos[i] - part_pos[i])))
                    ok[worse] = False
        spare = [i for i in legs if not ok[i]]
        found, placed = [], {}
        for j, c in enumerate(self.spec.contacts):
            Rj = top_R @ c.pose[:3, :3]
            axis = top_R[:, 1]
            d = X - contacts[j, :3]
            ax = d @ axis
            rad = np.linalg.norm(d - ax[:, None] * axis, axis=1)
            n = int(((rad <= s.radius) & (ax >= s.above[0]) & (ax <= s.above[1])).sum())
            seat = contacts[j, :3] + top_R @ (c.pose[:3, 3] - self.spec.contact_mouth(j))
            entry = {"hole": j, "points": n, "leg": None, "fit_shift_mm": None}
            found.append(entry)
            if n < s.min_points:
                continue
            def on_axis(x):  # seated, or standing in the hole up to 30 mm higher
                o = x - seat
                u = float(o @ axis)
                return np.linalg.norm(o - u * axis) <= s.explained and -s.explained <= u <= 0.03 + s.explained

            if any(ok[i] and on_axis(part_pos[i]) for i in legs):
                entry["leg"] = "explained"
                continue
            if not spare:  # every leg's fit was accepted, yet one hole holds a leg none of them is:
                # the accepted leg with the least cloud of its own (points nearer it than any
                # other part, within its radius) is the wrong one
                steal = self._weakest_leg(X, part_pos, [i for i in legs if ok[i] and i not in placed])
                if steal is None:
                    continue
                ok[steal] = False
                spare.append(steal)
                entry["stolen"] = int(steal)
            leg = min(spare, key=lambda i: float(np.linalg.norm(part_pos[i] - seat)))
            spare.remove(leg)
            near = torch.as_tensor(free & (np.linalg.norm(points.double().numpy() - seat, axis=1)
                                           <= ref.radius[leg] + ref.cfg.crop))[None]
            tw = [Rj @ _turn_about_y(k, 8) for k in range(2)]  # a square leg: eighth turns cover it
            ups = [0.0, 0.015, 0.03]  # seated, or standing in the hole higher up (inserted)
            R0 = torch.as_tensor(np.stack([R for _ in ups for R in tw]), dtype=torch.float32)[None]
            t0 = torch.as_tensor(np.stack([seat + u * axis for u in ups for _ in tw]), dtype=torch.float32)[None]
            res = icp_grid(pts, ref.grids[leg], R0.contiguous(), t0.contiguous(), ref.cfg.radii, near)
            t, R = res.t[0].double().numpy(), res.R[0].double().numpy()
            shift = float(np.linalg.norm(t - seat))
            entry["fit_shift_mm"] = round(shift * 1000, 1)
            off = t - seat
            up = float(off @ axis)
            if np.linalg.norm(off - up * axis) > s.max_shift or not -s.max_shift <= up <= 0.03 + s.max_shift:
                t, R = seat, Rj
            part_pos[leg], quats[leg] = t, mat_to_quat(R)
            entry["leg"] = int(leg)
            placed[int(leg)] = j
        free_found = []
        if s.free_legs and spare:
            fitted = [self.base] + [i for i in legs if ok[i] or i in placed]
            free_found = self._free_legs(points, free, part_pos, quats, fitted, spare)
        return {"holes": found, "placed": placed, "free": free_found}

    def _weakest_leg(self, X: np.ndarray, part_pos: np.ndarray, cands: list[int]) -> int | None:
        """Of the legs ``cands``, the one with the fewest points of ``X`` (world m) that lie
        within its radius and nearer it than any other part; None without candidates."""
        if not cands:
            return None
        d = np.linalg.norm(X[:, None, :] - part_pos[None], axis=-1)  # (N, P)
        nearest = d.argmin(1)
        support = {i: int(((nearest == i) & (d[:, i] <= self.refiner.radius[i])).sum()) for i in cands}
        return min(cands, key=lambda i: (support[i], i))

    def _free_legs(self, points, free: np.ndarray, part_pos: np.ndarray, quats: np.ndarray, fitted: list[int],
                   spare: list[int]) -> list[dict]:
        """Legs for the ``spare`` ids from the clusters of unexplained points (:class:`SeatedSearch`)."""
        import torch

        s, ref = self.seated, self.refiner
        P = points.float()
        left = torch.as_tensor(free) & (P[:, 2] > 0.004)
        for i in fitted:
            R = torch.as_tensor(quat_to_mat(quats[i]), dtype=torch.float32)
            local = (P - torch.as_tensor(part_pos[i], dtype=torch.float32)) @ R
            near, _, valid = ref.grids[i].lookup(local)
            left &= ~(valid & ((local - near).norm(dim=-1) <= s.surface))
        idx = torch.nonzero(left).flatten()
        if len(idx) < s.min_cluster:
            return []
        X = P[idx]
        adj = torch.cdist(X, X) <= s.cluster_radius
        label = torch.arange(len(X))
        for _ in range(len(X)):  # single linkage: propagate the smallest label to neighbours
            new = torch.where(adj, label[None, :], len(X)).min(dim=1).values
            new = torch.minimum(new, label)
            if torch.equal(new, label):
                break
            label = new
        groups = []
        for g in torch.unique(label):
            members = X[label == g]
            ext = float((members.max(0).values - members.min(0).values).norm())
            if len(members) >= s.min_cluster and ext <= s.max_extent:
                groups.append(members)
        groups.sort(key=len, reverse=True)
        out = []
        for members, leg in zip(groups, list(spare)):
            c = members.double().mean(0).numpy()
            starts = [_RX90] + [np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0, 0, 1.0]])
                                for a in np.arange(4) * np.pi / 4]  # standing; lying at four headings
            R0 = torch.as_tensor(np.stack(starts), dtype=torch.float32)[None]
            t0 = torch.as_tensor(np.stack([c] * len(starts)), dtype=torch.float32)[None]
            mask = (torch.as_tensor(free) & ((P - torch.as_tensor(c, dtype=torch.float32)).norm(dim=-1)
                                              <= ref.radius[leg] + ref.cfg.crop))[None]
            res = icp_grid(P[None], ref.grids[leg], R0.contiguous(), t0.contiguous(), ref.cfg.radii, mask)
            t, R = res.t[0].double().numpy(), res.R[0].double().numpy()
            if np.linalg.norm(t - c) > ref.radius[leg]:  # the fit ran off: keep the cluster's centre
                t, R = c, _RX90
            part_pos[leg], quats[leg] = t, mat_to_quat(R)
            spare.remove(leg)
            out.append({"leg": int(leg), "points": int(len(members)), "inliers": int(res.inliers[0])})
        return out

    def _search_tabletop(self, points, ee_pos, ee_quat, width: float, centre: np.ndarray,
                         fitted_R: np.ndarray | None, corner: np.ndarray | None = None) -> dict:
        """Multi-start fit of the tabletop's mesh around ``centre`` (:class:`TabletopSearch`)."""
        import torch

        s, ref = self.search, self.refiner
        if ref is None:
            ref = self.refiner = GeometricRefiner(self.spec, self.rotation)
        pts = points.float()[None]
        free = ref.robot_mask(pts, torch.as_tensor(ee_pos)[None], torch.as_tensor(ee_quat)[None], torch.tensor([width]))
        off = (np.arange(s.grid) - (s.grid - 1) / 2) * s.step
        psi = np.arange(s.headings) * (2 * np.pi / self.spec.parts[self.base].symmetry / s.headings)
        R0, t0 = [], []
        centres = [centre] + ([np.array([corner[0], corner[1], centre[2]])] if corner is not None else [])
        for a in psi:
            c, sn = np.cos(a), np.sin(a)
            R = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]]) @ _RX90
            for ctr in centres:
                for dx in off:
                    for dy in off:
                        R0.append(R)
                        t0.append(ctr + [dx, dy, 0.0])
        if fitted_R is not None:
            R0.append(fitted_R)
            t0.append(centre)
        R0 = torch.as_tensor(np.stack(R0), dtype=torch.float32)[None]
        t0 = torch.as_tensor(np.stack(t0), dtype=torch.float32)[None]
        reach = float(np.abs(off).max()) * np.sqrt(2) + ref.radius[self.base] + ref.cfg.crop
        mask = torch.zeros_like(free)
        for ctr in centres:
            mask |= free & ((pts - torch.as_tensor(ctr, dtype=torch.float32)).norm(dim=-1) <= reach)
        res = icp_grid(pts, ref.grids[self.base], R0.contiguous(), t0.contiguous(), ref.cfg.radii, mask, keep=4)
        n_in = int(res.inliers[0])
        return {"ok": n_in >= s.min_inliers, "inliers": n_in, "R": res.R[0].double().numpy(),
                "t": res.t[0].double().numpy(), "starts": int(R0.shape[1])}


class EstimatedScene:
    """The planner's scene provider on the deployable path: ``obs -> SceneView`` (estimate).

    Args:
        estimator: a :class:`SceneEstimator` (e.g. ``SceneEstimator.from_policy(policy)``).
        cloud_source: makes the world cloud from the observation (``cloud(obs)`` returning a
            :class:`~qdp.perception.types.PointCloud` or an ``(N, 3)`` array) of the encoder's
            point count: on a rig, :class:`qdp.perception.frames.RigCloud` (reads ``frames`` and
            ``time``); in simulation also :class:`qdp.perception.rendered.RenderedCloud`.

    Reads ``obs["robot"]`` (``ee_pos``, ``ee_quat``, ``gripper_width``) and
    ``obs["stabilize_target"]`` (rig configuration), and whatever the cloud source reads: a rig
    observation (``robot``, ``time``, ``frames``, ``stabilize_target``) is enough. ``last_cloud``
    keeps the points of the last call (diagnostics).
    """

    def __init__(self, estimator: SceneEstimator, cloud_source):
        if not isinstance(estimator, SceneEstimator):
            raise TypeError(f"estimator must be a SceneEstimator, got {type(estimator).__name__}")
        if not callable(getattr(cloud_source, "cloud", None)):
            raise TypeError("cloud_source must have a cloud(obs) method (a CloudSource, e.g. RigCloud)")
        self.estimator, self.cloud_source = estimator, cloud_source
        self.last_cloud: np.ndarray | None = None

    def __call__(self, obs: dict) -> SceneView:
        try:
            r, target = obs["robot"], obs["stabilize_target"]
        except (KeyError, TypeError):
            raise ValueError("EstimatedScene needs obs['robot'] (proprioception) and obs['stabilize_target'] "
                             "(the fixture's calibrated pose)") from None
        pc = self.cloud_source.cloud(obs)
        pts = np.asarray(getattr(pc, "points", pc), dtype=np.float32)
        self.last_cloud = pts
        return self.estimator.estimate(pts, r["ee_pos"], r["ee_quat"], r["gripper_width"], target)


__all__ = ["EstimatedScene", "HOLES", "SOURCES", "SceneEstimator", "SceneView", "SeatedSearch", "TabletopSearch"]
