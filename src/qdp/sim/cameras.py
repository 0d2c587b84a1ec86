"""Headless cameras: RGB, metric depth and per-part instance segmentation, with calibration.

Segmentation labels: ``0`` background (work table, fixture, sky), ``1 + i`` part ``i`` of the
furniture (``FurnitureSpec.parts`` order), ``1 + P`` the robot.

Calibration follows OpenCV conventions so the same fusion code serves simulated and real
cameras: ``intrinsics`` is the ``(3, 3)`` pinhole matrix ``K`` in pixels, ``cam_to_world`` the
``(4, 4)`` pose of the camera with x right, y down and z forward (the optical axis).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

# OpenGL camera (x right, y up, looking along -z) to OpenCV (x right, y down, along +z).
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclass
class CameraFrame:
    """One rendered view.

    Attributes:
        rgb: ``(H, W, 3)`` uint8.
        depth: ``(H, W)`` float32, metres along the optical axis (0 where nothing was hit).
        segmentation: ``(H, W)`` int32 labels (module docstring).
        intrinsics: ``(3, 3)`` float64.
        cam_to_world: ``(4, 4)`` float64, OpenCV convention.
    """

    rgb: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray
    intrinsics: np.ndarray
    cam_to_world: np.ndarray


class CameraRig:
    """Renders named MuJoCo cameras of a model at a fixed image size."""

    def __init__(self, model: mujoco.MjModel, geom_labels: np.ndarray, height: int = 240, width: int = 320):
        if height <= 0 or width <= 0:
            raise ValueError(f"image size must be positive, got {height}x{width}")
        if height > model.vis.global_.offheight or width > model.vis.global_.offwidth:
            raise ValueError(
                f"image size {height}x{width} exceeds the offscreen buffer "
                f"{model.vis.global_.offheight}x{model.vis.global_.offwidth}"
            )
        self.model = model
        self.height, self.width = height, width
        self.geom_labels = np.asarray(geom_labels, dtype=np.int32)
        self._renderer: mujoco.Renderer | None = None

    @property
    def renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, self.height, self.width)
            except Exception as e:  # no GL context available
                raise RuntimeError(
                    f"could not create an offscreen renderer with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: {e}. "
                    "Headless rendering needs EGL (Debian: libegl1 libgl1-mesa-dri) or OSMesa "
                    "(libosmesa6, then MUJOCO_GL=osmesa); the README's set-up installs them. MuJoCo "
                    "reads MUJOCO_GL when it is first imported: import qdp before mujoco, or set it "
                    "in the environment."
                ) from e
        return self._renderer

    def camera_id(self, name: str) -> int:
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cid < 0:
            names = [self.model.camera(i).name for i in range(self.model.ncam)]
            raise ValueError(f"unknown camera {name!r}; this scene has {names}")
        return cid

    def intrinsics(self, name: str) -> np.ndarray:
        fovy = np.deg2rad(self.model.cam_fovy[self.camera_id(name)])
        f = 0.5 * self.height / np.tan(fovy / 2)
        return np.array([[f, 0, (self.width - 1) / 2], [0, f, (self.height - 1) / 2], [0, 0, 1.0]])

    def cam_to_world(self, data: mujoco.MjData, name: str) -> np.ndarray:
        cid = self.camera_id(name)
        T = np.eye(4)
        T[:3, :3] = data.cam_xmat[cid].reshape(3, 3) @ _GL_TO_CV
        T[:3, 3] = data.cam_xpos[cid]
        return T

    def render(self, data: mujoco.MjData, name: str, rgb: bool = True, depth: bool = True,
               segmentation: bool = True) -> CameraFrame:
        r = self.renderer
        cid = self.camera_id(name)
        H, W = self.height, self.width
        out_rgb = np.zeros((H, W, 3), np.uint8)
        out_depth = np.zeros((H, W), np.float32)
        out_seg = np.zeros((H, W), np.int32)
        r.update_scene(data, camera=cid)
        if rgb:
            out_rgb = r.render().copy()
        if depth:
            r.enable_depth_rendering()
            dd = r.render().astype(np.float32)
            r.disable_depth_rendering()
            far = self.model.vis.map.zfar * self.model.stat.extent
            dd[dd >= 0.999 * far] = 0.0
            out_depth = dd
        if segmentation:
            r.enable_segmentation_rendering()
            seg = r.render()
            r.disable_segmentation_rendering()
            ids, types = seg[..., 0], seg[..., 1]
            is_geom = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
            out_seg[is_geom] = self.geom_labels[ids[is_geom]]
        return CameraFrame(out_rgb, out_depth, out_seg, self.intrinsics(name), self.cam_to_world(data, name))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
