"""PNG pictures of a cloud coloured by label, from a chosen viewpoint (PIL only).

Points are projected by a pinhole camera looking from ``eye`` at ``target`` (world z up) and
drawn far to near as discs whose radius shrinks with distance, so nearer points cover farther
ones. Colours: table/background grey, one colour per part, robot dark blue, unknown black.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from qdp.perception.types import PointCloud

_PART_COLOURS = [
    (230, 159, 0), (86, 180, 233), (0, 158, 115), (240, 228, 66), (213, 94, 0), (204, 121, 167),
    (120, 200, 60), (170, 110, 40),
]
_BG, _ROBOT, _UNKNOWN = (150, 150, 150), (40, 60, 140), (30, 30, 30)

# Named viewpoints (eye, target), world m: over the scene box from four sides and from above.
VIEWS = {
    "front": ((1.15, -0.20, 0.70), (0.52, 0.0, 0.12)),
    "rear": ((-0.05, -0.60, 0.75), (0.52, 0.0, 0.12)),
    "left": ((0.52, 0.85, 0.65), (0.52, 0.0, 0.12)),
    "right": ((0.55, -0.85, 0.65), (0.52, 0.0, 0.12)),
    "top": ((0.52, -0.001, 0.95), (0.52, 0.0, 0.0)),
}


def label_colours(labels: np.ndarray, n_parts: int) -> np.ndarray:
    """``(N, 3)`` uint8 colours of labels (module docstring)."""
    labels = np.asarray(labels)
    out = np.empty((len(labels), 3), np.uint8)
    out[:] = _UNKNOWN
    out[labels == 0] = _BG
    for i in range(n_parts):
        out[labels == 1 + i] = _PART_COLOURS[i % len(_PART_COLOURS)]
    out[labels == 1 + n_parts] = _ROBOT
    return out


def _look_at(eye, target):
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    f = target - eye
    if np.linalg.norm(f) < 1e-9:
        raise ValueError("eye and target coincide; choose a viewpoint away from the target")
    f /= np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0])
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-6:
        r = np.array([1.0, 0.0, 0.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)  # image y (down)
    return eye, np.stack([r, d, f])  # rows: camera axes in world


def render_png(cloud: PointCloud, path, n_parts: int, view: str | tuple = "front",
               size: tuple[int, int] = (640, 480), fovy_deg: float = 45.0, point_size: float = 3.0,
               title: str | None = None, part_names: list[str] | None = None) -> Path:
    """Write a PNG of ``cloud`` seen from ``view`` (a name of ``VIEWS`` or ``(eye, target)``).

    Args:
        cloud: the points and labels.
        path: output ``.png``.
        n_parts: parts in the scene (for the label colours: ``1 + n_parts`` is the robot).
        size: ``(width, height)`` pixels.
        point_size: disc radius in pixels at 0.5 m.
        title: text at the top left; ``part_names`` label the legend.

    Returns:
        The path written.
    """
    from PIL import Image, ImageDraw

    if len(cloud) == 0:
        raise ValueError("the cloud is empty; nothing to draw")
    if isinstance(view, str):
        if view not in VIEWS:
            raise ValueError(f"unknown view {view!r}; choose one of {sorted(VIEWS)} or give (eye, target)")
        eye, target = VIEWS[view]
    else:
        eye, target = view
    eye, R = _look_at(eye, target)
    W, H = size
    f = 0.5 * H / np.tan(np.deg2rad(fovy_deg) / 2)
    pc = (cloud.points.astype(np.float64) - eye) @ R.T
    front = pc[:, 2] > 1e-3
    pc, cols = pc[front], label_colours(cloud.labels, n_parts)[front]
    u = f * pc[:, 0] / pc[:, 2] + W / 2
    v = f * pc[:, 1] / pc[:, 2] + H / 2
    rad = np.clip(point_size * 0.5 / pc[:, 2], 1.0, 12.0)
    # shade by depth so the shape reads: nearer is brighter
    z = pc[:, 2]
    shade = 1.0 - 0.45 * (z - z.min()) / max(float(np.ptp(z)), 1e-6)
    cols = (cols * shade[:, None]).astype(np.uint8)
    img = Image.new("RGB", (W, H), (255, 255, 255))
    dr = ImageDraw.Draw(img)
    for k in np.argsort(-z):
        x, y, r = u[k], v[k], rad[k]
        if -r <= x < W + r and -r <= y < H + r:
            dr.ellipse((x - r, y - r, x + r, y + r), fill=tuple(int(c) for c in cols[k]))
    names = part_names or [f"part {i}" for i in range(n_parts)]
    present = set(np.unique(cloud.labels).tolist())
    legend = [(0, "table", _BG)] + [(1 + i, names[i], _PART_COLOURS[i % len(_PART_COLOURS)]) for i in range(n_parts)] + \
        [(1 + n_parts, "robot", _ROBOT), (-1, "unknown", _UNKNOWN)]
    y = H - 16 * sum(1 for lab, _, _ in legend if lab in present) - 6
    for lab, name, col in legend:
        if lab in present:
            dr.rectangle((8, y + 2, 18, y + 12), fill=col)
            dr.text((24, y), f"{name} ({int(np.sum(cloud.labels == lab))})", fill=(0, 0, 0))
            y += 16
    if title:
        dr.text((8, 6), title, fill=(0, 0, 0))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)
    return path
