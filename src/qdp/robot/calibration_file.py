"""The rig's calibration file: where each camera is in the robot base frame.

Written by ``qdp calibrate`` (:mod:`qdp.robot.calibration`), read by the rig back-ends
(:mod:`qdp.robot.sim`, :mod:`qdp.robot.realsense`) and by ``qdp deploy``. JSON::

    {"schema": "qdp-rig-calibration", "schema_version": 1, "frame": "robot_base",
     "cameras": [{"name": "front", "serial": "123456789012",
                  "cam_to_world": 4x4,          # camera (OpenCV axes) -> robot base, m
                  "intrinsics": 3x3 | null,     # null: the device's factory intrinsics
                  "width": 320, "height": 240,  # the stream the intrinsics belong to (optional)
                  "residuals": {...}}],         # what the calibration measured (optional)
     "fixture": {"stabilize_target": [x, y, z, qw, qx, qy, qz]},   # optional
     "method": "...", "created": "..."}

``cam_to_world`` keeps the key of the older files of :func:`qdp.perception.realrig.load_frames`
(``{"cameras": [{"serial", "name", "cam_to_world"}]}``), which this reader also accepts; the
"world" of a deployment is the robot's base frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from qdp.common.files import write_json_atomic

SCHEMA = "qdp-rig-calibration"


class CalibrationError(ValueError):
    """A calibration file that cannot be used (what is wrong and what to do is in the message)."""


@dataclass(frozen=True)
class CameraCalibration:
    """One camera: ``cam_to_world (4, 4)`` (camera -> robot base, OpenCV axes, m),
    ``intrinsics (3, 3)`` or None (the device's own), the stream size, the device serial."""

    name: str
    cam_to_world: np.ndarray
    intrinsics: np.ndarray | None = None
    serial: str | None = None
    width: int | None = None
    height: int | None = None
    residuals: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = {"name": self.name, "serial": self.serial, "cam_to_world": np.asarray(self.cam_to_world).tolist(),
             "intrinsics": None if self.intrinsics is None else np.asarray(self.intrinsics).tolist()}
        if self.width is not None:
            d["width"], d["height"] = int(self.width), int(self.height)
        if self.residuals:
            d["residuals"] = self.residuals
        return d


def _rigid(T, where: str) -> np.ndarray:
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: cam_to_world must be a 4x4 list of numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CalibrationError(f"{where}: cam_to_world must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise CalibrationError(f"{where}: cam_to_world is not a rigid transform (orthonormal rotation, det +1, last "
                               "row 0 0 0 1); check it is camera-to-base and not transposed")
    return T


@dataclass(frozen=True)
class RigCalibration:
    """Every camera of a rig, and optionally the fixture's calibrated pose."""

    cameras: tuple[CameraCalibration, ...]
    stabilize_target: np.ndarray | None = None
    method: str = ""
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if not self.cameras:
            raise CalibrationError("a rig calibration needs at least one camera")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise CalibrationError(f"camera names must be unique, got {names}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def camera(self, name: str) -> CameraCalibration:
        for c in self.cameras:
            if c.name == name:
                return c
        raise CalibrationError(f"no camera {name!r} in the calibration (cameras: {list(self.names)})")

    def to_dict(self) -> dict:
        d = {"schema": SCHEMA, "schema_version": 1, "frame": "robot_base",
             "cameras": [c.to_dict() for c in self.cameras], "method": self.method, **self.extra}
        if self.stabilize_target is not None:
            d["fixture"] = {"stabilize_target": np.asarray(self.stabilize_target).tolist()}
        return d

    def save(self, path) -> Path:
        """Write atomically (a crash leaves the old file or the new one, never half of one)."""
        return write_json_atomic(path, self.to_dict())

    @classmethod
    def from_dict(cls, d: dict, where: str = "calibration") -> "RigCalibration":
        if not isinstance(d, dict) or not isinstance(d.get("cameras"), list):
            raise CalibrationError(f"{where}: expected a JSON object with a 'cameras' list (a file written by "
                                   "qdp calibrate)")
        if d.get("schema", SCHEMA) != SCHEMA:
            raise CalibrationError(f"{where}: schema {d.get('schema')!r} is not {SCHEMA!r}")
        cams = []
        for i, c in enumerate(d["cameras"]):
            w = f"{where}: camera {i}"
            if not isinstance(c, dict) or "cam_to_world" not in c:
                raise CalibrationError(f"{w}: each camera needs 'name' and 'cam_to_world' (4x4)")
            name = str(c.get("name") or c.get("serial") or f"cam{i}")
            K = c.get("intrinsics")
            if K is not None:
                K = np.asarray(K, dtype=np.float64)
                if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
                    raise CalibrationError(f"{w} ({name}): intrinsics must be a 3x3 pinhole matrix with fx, fy > 0")
            cams.append(CameraCalibration(name, _rigid(c["cam_to_world"], f"{w} ({name})"), K,
                                          None if c.get("serial") is None else str(c["serial"]),
                                          c.get("width"), c.get("height"), dict(c.get("residuals") or {})))
        st = (d.get("fixture") or {}).get("stabilize_target")
        if st is not None:
            st = np.asarray(st, dtype=np.float64)
            if st.shape != (7,) or not np.all(np.isfinite(st)):
                raise CalibrationError(f"{where}: fixture.stabilize_target must be [x, y, z, qw, qx, qy, qz]")
        extra = {k: v for k, v in d.items() if k not in ("schema", "schema_version", "frame", "cameras", "fixture", "method")}
        return cls(tuple(cams), st, str(d.get("method", "")), extra)

    @classmethod
    def load(cls, path) -> "RigCalibration":
        p = Path(path)
        if not p.is_file():
            raise CalibrationError(f"calibration file {p} does not exist; make one with qdp calibrate "
                                   "(or --calibration sim for the simulator's own cameras)")
        try:
            d = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise CalibrationError(f"{p} is not valid JSON ({e}); re-run qdp calibrate") from None
        return cls.from_dict(d, str(p))


__all__ = ["CalibrationError", "CameraCalibration", "RigCalibration", "SCHEMA"]
