"""Set-of-Mark annotation: numbered marks on segments and contact points, tracked over an episode.

A :class:`Mark` is either a *region* (a segment: a part or the robot) or a *hole* (a contact
point, placed at its position projected into the image). Each mark carries its geometric state
in the world frame, back-projected from the metric depth image with the camera calibration
(OpenCV convention, :mod:`qdp.sim.cameras`): this is what the offline reasoner reads in place
of pixels, and what the tracker matches on.

:class:`MarkTracker` keeps region ids consistent across frames: new masks are assigned to the
previous ones by an optimal assignment on mask IoU, 3-D centroid distance and size; a mark that
disappears keeps its id and is matched again when it reappears. Hole ids are the contact index
offset after the initial region ids, so they never change.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from qdp.planner.segmenter import Segment

PALETTE = [
    (230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240),
    (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (170, 110, 40), (128, 0, 0),
]


@dataclass
class Mark:
    """One numbered marker.

    Attributes:
        id: the number drawn on the image (1, 2, ...).
        kind: ``"region"`` or ``"hole"``.
        pixel: ``(2,)`` float (u, v) where the number is drawn (inside the mask for regions).
        visible: whether the mark is in the current image (a lost region keeps its id).
        mask: ``(H, W)`` bool for regions, ``None`` for holes.
        label: the segment's source label (grounding only), ``None`` for holes / SAM 2.
        contact: contact index of a hole mark, else ``None``.
        centroid: ``(3,)`` world position, m (mean of back-projected pixels; a hole's position).
        lo, hi: ``(3,)`` world axis-aligned bounds of the back-projected pixels, m.
        area: mask size in pixels (0 for holes).
        foot_pixel: ``(2,)`` (u, v) of the lowest visible 3-D point of a region.
        foot: ``(3,)`` that lowest point in the world, m (the robot's: its fingertips).
        bbox: ``(4,)`` pixel box (u0, v0, u1, v1) of a region's mask.
        covered: for a hole, something is in front of it (e.g. a leg standing in it).
        touching: ids of visible regions whose masks meet this one's at a similar depth
            (within 3 cm): objects in contact, as seen in the image.
    """

    id: int
    kind: str
    pixel: np.ndarray
    visible: bool = True
    mask: np.ndarray | None = field(default=None, repr=False)
    label: int | None = None
    contact: int | None = None
    centroid: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lo: np.ndarray = field(default_factory=lambda: np.zeros(3))
    hi: np.ndarray = field(default_factory=lambda: np.zeros(3))
    area: int = 0
    foot_pixel: np.ndarray = field(default_factory=lambda: np.zeros(2))
    foot: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bbox: np.ndarray = field(default_factory=lambda: np.zeros(4))
    covered: bool = False
    touching: list = field(default_factory=list)

    def facts(self, with_id: bool = True) -> dict:
        """JSON-ready geometric state (m, pixels), as given to the offline reasoner."""
        r = lambda a, k=4: [round(float(x), k) for x in a]
        d: dict = {"kind": self.kind, "visible": bool(self.visible), "pixel": r(self.pixel, 1)}
        if with_id:
            d = {"id": int(self.id), **d}
        if self.kind == "hole":
            d.update(position=r(self.centroid), covered=bool(self.covered))
        else:
            d.update(centroid=r(self.centroid), lo=r(self.lo), hi=r(self.hi), area=int(self.area),
                     foot_pixel=r(self.foot_pixel, 1), foot=r(self.foot), bbox=r(self.bbox, 1),
                     touching=list(self.touching))
        return d


# ------------------------------------------------------------------ geometry
def backproject(depth: np.ndarray, intrinsics: np.ndarray, cam_to_world: np.ndarray,
                mask: np.ndarray) -> np.ndarray:
    """World points ``(N, 3)`` (m) of the masked pixels with valid depth."""
    v, u = np.nonzero(mask & (depth > 0))
    z = depth[v, u].astype(np.float64)
    K = intrinsics
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    pc = np.stack([x, y, z], axis=1)
    return pc @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]


def project(points: np.ndarray, intrinsics: np.ndarray, cam_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``(N, 2)`` (u, v) and depths ``(N,)`` (m) of world points ``(N, 3)``."""
    T = np.linalg.inv(cam_to_world)
    pc = np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    z = pc[:, 2]
    uv = (pc[:, :2] / np.maximum(z[:, None], 1e-9)) * [intrinsics[0, 0], intrinsics[1, 1]] + intrinsics[:2, 2]
    return uv, z


def interior_point(mask: np.ndarray) -> np.ndarray:
    """A pixel (u, v) well inside ``mask``: the centroid if it is inside, else the mask pixel
    farthest from the boundary among those nearest the centroid (cheap: erode, then nearest)."""
    v, u = np.nonzero(mask)
    c = np.array([u.mean(), v.mean()])
    m = mask
    for _ in range(4):  # erode a few pixels while something is left
        e = m.copy()
        e[1:] &= m[:-1]; e[:-1] &= m[1:]; e[:, 1:] &= m[:, :-1]; e[:, :-1] &= m[:, 1:]
        if e.sum() < 5:
            break
        m = e
    vi, ui = np.nonzero(m)
    k = int(np.argmin((ui - c[0]) ** 2 + (vi - c[1]) ** 2))
    return np.array([float(ui[k]), float(vi[k])])


def region_geometry(mask: np.ndarray, depth: np.ndarray, K: np.ndarray, T: np.ndarray) -> dict:
    pts = backproject(depth, K, T, mask)
    v, u = np.nonzero(mask)
    if len(pts) == 0:
        pts = np.zeros((1, 3))
        low_uv = np.array([u.mean(), v.max()])
    else:
        vv, uu = np.nonzero(mask & (depth > 0))
        k = int(np.argmin(pts[:, 2]))
        low_uv = np.array([uu[k], vv[k]], dtype=float)
    low = pts[int(np.argmin(pts[:, 2]))]
    return dict(centroid=pts.mean(0), lo=np.percentile(pts, 1, axis=0), hi=np.percentile(pts, 99, axis=0),
                area=int(mask.sum()), foot_pixel=low_uv, foot=low.copy(),
                bbox=np.array([u.min(), v.min(), u.max(), v.max()], dtype=float))


def hole_marks(contacts: np.ndarray, depth: np.ndarray, K: np.ndarray, T: np.ndarray, first_id: int) -> list[Mark]:
    """Marks of the contact points ``contacts (C, 7)`` (world poses) projected into the image.

    A hole is ``covered`` when the depth image sees something more than 1 cm in front of it.
    """
    pos = np.asarray(contacts)[:, :3]
    uv, z = project(pos, K, T)
    H, W = depth.shape
    out = []
    for j in range(len(pos)):
        u, v = uv[j]
        inside = 0 <= u < W and 0 <= v < H and z[j] > 0
        covered = False
        if inside:
            d = float(depth[int(v), int(u)])
            covered = 0 < d < z[j] - 0.01
        out.append(Mark(first_id + j, "hole", uv[j].copy(), visible=bool(inside), contact=j,
                        centroid=pos[j].copy(), lo=pos[j].copy(), hi=pos[j].copy(), covered=covered))
    return out


# ------------------------------------------------------------------ tracking
def linear_assignment(cost: np.ndarray) -> list[tuple[int, int]]:
    """Minimum-cost assignment of rows to columns of ``cost (R, C)`` (Hungarian method).

    Returns ``min(R, C)`` ``(row, col)`` pairs.
    """
    cost = np.asarray(cost, dtype=np.float64)
    transposed = cost.shape[0] > cost.shape[1]
    a = cost.T if transposed else cost
    n, m = a.shape
    INF = float("inf")
    u, v = np.zeros(n + 1), np.zeros(m + 1)
    p, way = np.zeros(m + 1, dtype=int), np.zeros(m + 1, dtype=int)
    for i in range(1, n + 1):
        p[0], j0 = i, 0
        minv = np.full(m + 1, INF)
        used = np.zeros(m + 1, dtype=bool)
        while True:
            used[j0] = True
            i0, delta, j1 = p[j0], INF, 0
            for j in range(1, m + 1):
                if not used[j]:
                    cur = a[i0 - 1, j - 1] - u[i0] - v[j]
                    if cur < minv[j]:
                        minv[j], way[j] = cur, j0
                    if minv[j] < delta:
                        delta, j1 = minv[j], j
            for j in range(m + 1):
                if used[j]:
                    u[p[j]] += delta
                    v[j] -= delta
                else:
                    minv[j] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while True:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
            if j0 == 0:
                break
    pairs = [(int(p[j] - 1), j - 1) for j in range(1, m + 1) if p[j] > 0]
    return [(c, r) for r, c in pairs] if transposed else pairs


class MarkTracker:
    """Assigns persistent mark ids to the segments of successive frames.

    Cost between a previous mark and a new segment: the distance between their 3-D centroids
    over ``dist_scale``, plus ``1 - IoU`` of the masks, plus the relative difference of their
    3-D sizes (all terms always apply, so the assignment minimises the total motion: the robot
    moves one part at a time); pairs above ``max_cost`` are not matched. Unmatched segments get new ids;
    unmatched marks stay (invisible) and can be matched later.

    A segmenter that names its instances (the simulator's segmentation on the paper's protocol;
    SAM 2's video predictor keeps object ids the same way) decides identity outright: a mark and
    a segment of the same label match at no cost, of different labels never. Geometry alone
    cannot tell four identical legs apart once two of them have stood near each other, and a mark
    that moves to another leg carries that leg's history with it (the planner then screws an
    already screwed leg, or grasps one it holds). Label-free masks (the deployable path strips
    the labels) are tracked by the geometric cost alone.

    Args:
        dist_scale: metres of centroid distance that cost as much as no overlap at all.
        max_cost: gate of the assignment.
    """

    def __init__(self, dist_scale: float = 0.05, max_cost: float = 25.0):
        self.dist_scale, self.max_cost = float(dist_scale), float(max_cost)
        self.regions: dict[int, Mark] = {}
        self.hole_first_id: int | None = None
        self.frames = 0

    def reset(self) -> None:
        self.regions.clear()
        self.hole_first_id = None
        self.frames = 0

    def predict(self, mark_id: int, centroid) -> None:
        """Motion prior from a commanded skill: the region ``mark_id`` is expected at
        ``centroid`` (world, m) in the next frame (its old mask no longer counts)."""
        if mark_id in self.regions:
            m = self.regions[mark_id]
            m.centroid = np.asarray(centroid, dtype=np.float64).copy()
            m.mask = None

    def _cost(self, a: Mark, g: dict, mask: np.ndarray, label: int | None = None) -> float:
        if a.label is not None and label is not None:
            return 0.0 if a.label == label else 1e9  # never matched (above any max_cost)
        size_a = np.linalg.norm(a.hi - a.lo)
        size_b = np.linalg.norm(g["hi"] - g["lo"])
        size = abs(size_a - size_b) / max(size_a, size_b, 1e-3)
        iou = 0.0
        if a.mask is not None:
            inter = np.logical_and(a.mask, mask).sum()
            if inter:
                iou = inter / np.logical_or(a.mask, mask).sum()
        return float(np.linalg.norm(a.centroid - g["centroid"]) / self.dist_scale + (1.0 - iou) + size)

    def update(self, segments: list[Segment], depth: np.ndarray, intrinsics: np.ndarray,
               cam_to_world: np.ndarray, contacts: np.ndarray | None = None) -> list[Mark]:
        """Marks of this frame: regions (tracked ids), then holes (ids after the first frame's
        regions), all with their geometry. Invisible regions are included with ``visible=False``."""
        geo = [region_geometry(s.mask, depth, intrinsics, cam_to_world) for s in segments]
        prev = [m for m in self.regions.values()]
        assigned: dict[int, int] = {}
        if prev and segments:
            cost = np.array([[self._cost(m, g, s.mask, s.label) for g, s in zip(geo, segments)] for m in prev])
            for r, c in linear_assignment(cost):
                if cost[r, c] <= self.max_cost:
                    assigned[c] = prev[r].id
        next_id = max([m.id for m in prev], default=0) + 1
        if self.hole_first_id is not None:
            next_id = max(next_id, self.hole_first_id + (0 if contacts is None else len(contacts)))
        # New segments are numbered left to right so the first frame reads naturally.
        order = sorted(range(len(segments)), key=lambda k: geo[k]["bbox"][0])
        for m in self.regions.values():
            m.visible = False
        for k in order:
            if k not in assigned:
                assigned[k] = next_id
                next_id += 1
            s, g = segments[k], geo[k]
            self.regions[assigned[k]] = Mark(
                assigned[k], "region", interior_point(s.mask), True, s.mask, s.label, None, **g)
        if self.hole_first_id is None:
            self.hole_first_id = next_id
        out = sorted(self.regions.values(), key=lambda m: m.id)
        vis = [m for m in out if m.visible]
        for m in out:
            m.touching = []
        for a in vis:
            grown = _dilate(a.mask, 2)
            for b in vis:
                if b.id <= a.id:
                    continue
                contact = grown & b.mask
                if contact.sum() < 3:
                    continue
                da = depth[_dilate(b.mask, 2) & a.mask]
                db = depth[contact]
                da, db = da[da > 0], db[db > 0]
                if len(da) and len(db) and abs(float(np.median(da)) - float(np.median(db))) < 0.03:
                    a.touching.append(b.id)
                    b.touching.append(a.id)
        if contacts is not None:
            out += hole_marks(contacts, depth, intrinsics, cam_to_world, self.hole_first_id)
        self.frames += 1
        return out


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    out = mask.copy()
    for _ in range(r):
        m = out.copy()
        m[1:] |= out[:-1]; m[:-1] |= out[1:]; m[:, 1:] |= out[:, :-1]; m[:, :-1] |= out[:, 1:]
        out = m
    return out


# ------------------------------------------------------------------ drawing
def _outline(mask: np.ndarray) -> np.ndarray:
    e = mask.copy()
    e[1:] &= mask[:-1]; e[:-1] &= mask[1:]; e[:, 1:] &= mask[:, :-1]; e[:, :-1] &= mask[:, 1:]
    return mask & ~e


def draw_marks(rgb: np.ndarray, marks: list[Mark], numbers: bool = True, alpha: float = 0.25,
               font_size: int | None = None) -> np.ndarray:
    """Set-of-Mark image ``(H, W, 3)`` uint8: per visible region a translucent fill, an outline
    and its number in a box; per visible hole a ring and its number. ``numbers=False`` draws
    nothing (the unannotated image of the *w/o marks* variant)."""
    img = np.asarray(rgb, dtype=np.uint8).copy()
    if not numbers:
        return img
    H, W = img.shape[:2]
    f = img.astype(np.float32)
    for m in marks:
        if m.kind != "region" or not m.visible or m.mask is None:
            continue
        col = np.array(PALETTE[m.id % len(PALETTE)], dtype=np.float32)
        f[m.mask] = (1 - alpha) * f[m.mask] + alpha * col
        f[_outline(m.mask)] = col
    pil = Image.fromarray(f.clip(0, 255).astype(np.uint8))
    d = ImageDraw.Draw(pil)
    font = ImageFont.load_default(size=font_size or max(10, H // 24))
    for m in marks:
        if not m.visible:
            continue
        u, v = float(m.pixel[0]), float(m.pixel[1])
        text = str(m.id)
        l, t, r, b = d.textbbox((0, 0), text, font=font)
        w, h = r - l + 4, b - t + 4
        x0, y0 = min(max(u - w / 2, 0), W - w), min(max(v - h / 2, 0), H - h)
        if m.kind == "hole":
            rad = max(3, H // 60)
            d.ellipse([u - rad, v - rad, u + rad, v + rad], outline=(255, 255, 0), width=2)
            x0, y0 = min(max(u + rad, 0), W - w), min(max(v - h - rad, 0), H - h)
            d.rectangle([x0, y0, x0 + w, y0 + h], fill=(255, 255, 0))
            d.text((x0 + 2 - l, y0 + 2 - t), text, fill=(0, 0, 0), font=font)
        else:
            d.rectangle([x0, y0, x0 + w, y0 + h], fill=(0, 0, 0))
            d.text((x0 + 2 - l, y0 + 2 - t), text, fill=(255, 255, 255), font=font)
    return np.asarray(pil)


def png_bytes(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.asarray(img, dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()
