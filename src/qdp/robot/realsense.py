"""Intel RealSense cameras (D435) behind the :class:`~qdp.robot.base.Rig` contract, over ``pyrealsense2``.

Optional extra: ``pip install pyrealsense2`` (it needs the system library ``libusb-1.0-0``),
imported when a :class:`RealSenseRig` is made, never at module level.

For each camera of a :class:`~qdp.robot.calibration_file.RigCalibration` (serial, name,
``cam_to_world``) the rig starts a pipeline (``rs.pipeline`` / ``rs.config.enable_device(serial)``)
with a depth stream (``z16``) and a colour stream (``rgb8``) of the same size and rate, aligns depth
to colour (``rs.align(rs.stream.color)``), and keeps each camera's latest frame:

* :meth:`RealSenseRig.read` polls every camera (``poll_for_frames``: it never waits), aligns what is
  new, and returns a :class:`~qdp.perception.frames.FrameSet` of
  :class:`~qdp.perception.fusion.RGBDFrame` (``depth (H, W) uint16`` raw units, ``depth_scale``
  m per unit from the device's depth sensor, ``intrinsics (3, 3)`` of the colour stream — the
  geometry the aligned depth has — unless the calibration gives them, ``cam_to_world (4, 4)`` from
  the calibration, ``rgb (H, W, 3) uint8``). A camera that delivers nothing new keeps its last frame
  *and its old stamp*, so the loop's freshness check (:func:`~qdp.perception.frames.check_frames`)
  stops the run when a camera goes silent; a camera that never delivered is absent from the set
  (``check_frames`` names it).
* Stamps are the host's ``time.monotonic()`` when the frame reached this process (when
  ``poll_for_frames`` returned it; earlier by the frame's age where librealsense reports its
  ``time_of_arrival``): the arm's state is stamped with the same clock
  (:mod:`qdp.robot.kinova`), so frame ages and the loop's time compare directly. The cameras'
  own timestamps (hardware or global-time domain) are on another clock and are not used. A stamp
  can be late by at most the interval between two ``read()`` calls.
* :meth:`RealSenseRig.planner_frame` returns a camera's latest frame (with colour);
  :meth:`RealSenseRig.clock` is ``time.monotonic``; :meth:`RealSenseRig.close` stops the pipelines.

The lens distortion of the colour stream is not applied (fusion back-projects with the pinhole
``K``; a D435's colour coefficients are small, but this was not measured on a device here).

``open_camera`` replaces how a camera is opened (tests feed ``rs.software_device`` frames through a
``rs.syncer``): everything after it — frames, alignment, data and intrinsics from the stream
profiles, the depth scale from the device's depth sensor — is the library's real code path.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from qdp.perception.frames import FrameError, FrameSet
from qdp.perception.fusion import RGBDFrame
from qdp.robot.calibration_file import CalibrationError, CameraCalibration, RigCalibration

INSTALL_HINT = ("reading RealSense cameras needs the optional package pyrealsense2: pip install pyrealsense2 "
                "(it needs the system library libusb-1.0-0: sudo apt-get install libusb-1.0-0)")

MAX_DRAIN = 8
"""At most this many queued framesets are taken per camera and ``read()``; the last is kept."""


def import_rs():
    """``pyrealsense2``, or ``ImportError`` with the install instructions."""
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        raise ImportError(f"{INSTALL_HINT} (import failed: {e})") from e
    return rs


@dataclass
class CameraStream:
    """An opened camera: ``poll_for_frames()`` returns a new ``rs.frameset`` or a falsy value
    (never blocks), ``device`` is its ``rs.device`` (depth scale, serial), ``stop()`` ends it."""

    poll_for_frames: Callable[[], Any]
    device: Any
    stop: Callable[[], None]


def open_pipeline(rs, cam: CameraCalibration, width: int, height: int, fps: int) -> CameraStream:
    """Start one camera's pipeline: depth ``z16`` and colour ``rgb8``, ``width x height`` at ``fps``."""
    pipe, cfg = rs.pipeline(), rs.config()
    if cam.serial is not None:
        cfg.enable_device(str(cam.serial))
    cfg.enable_stream(rs.stream.depth, int(width), int(height), rs.format.z16, int(fps))
    cfg.enable_stream(rs.stream.color, int(width), int(height), rs.format.rgb8, int(fps))
    profile = pipe.start(cfg)
    return CameraStream(pipe.poll_for_frames, profile.get_device(), pipe.stop)


def intrinsics_matrix(profile) -> np.ndarray:
    """``(3, 3)`` pinhole ``K`` of a video stream profile (``rs.intrinsics`` fx, fy, ppx, ppy)."""
    it = profile.as_video_stream_profile().get_intrinsics()
    return np.array([[it.fx, 0.0, it.ppx], [0.0, it.fy, it.ppy], [0.0, 0.0, 1.0]], dtype=np.float64)


class RealSenseRig:
    """RealSense D435 cameras as a :class:`~qdp.robot.base.Rig` (module docstring).

    Args:
        calibration: the rig's :class:`~qdp.robot.calibration_file.RigCalibration` (or a path to it);
            each camera needs its ``serial`` when there is more than one.
        width, height: the depth and colour streams' size; default the size the calibration's
            cameras give (``width`` / ``height`` of the file), else 640 x 480.
        fps: their rate (30).
        align: align depth to colour (True; False keeps depth in its own geometry, with the depth
            stream's intrinsics, and attaches colour only where the sizes agree).
        open_camera: ``(rs, camera calibration, width, height, fps) -> CameraStream``
            (default :func:`open_pipeline`).
        start_timeout_s: wait this long for every camera's first frame before returning
            (:meth:`wait_for_frames`; a camera starts streaming about a second after it is
            started); 0 returns at once.

    Raises :class:`~qdp.perception.frames.FrameError` when a camera cannot start or sends
    nothing within ``start_timeout_s`` (the cameras started so far are stopped again).
    """

    def __init__(self, calibration, width: int | None = None, height: int | None = None, fps: int = 30, *,
                 align: bool = True, open_camera: Callable[..., CameraStream] | None = None,
                 start_timeout_s: float = 10.0):
        if not isinstance(calibration, RigCalibration):
            calibration = RigCalibration.load(calibration)
        self.rs = rs = import_rs()
        self.calibration = calibration
        if width is None or height is None:
            sizes = {(int(c.width), int(c.height)) for c in calibration.cameras if c.width is not None}
            w, h = sizes.pop() if len(sizes) == 1 else (640, 480)
            width, height = width or w, height or h
        self.width, self.height, self.fps = int(width), int(height), int(fps)
        self.cameras: tuple[str, ...] = calibration.names
        if len(self.cameras) > 1:
            missing = [c.name for c in calibration.cameras if not c.serial]
            if missing:
                raise CalibrationError(f"camera(s) {missing} have no serial in the calibration; with several "
                                       "cameras each needs its device serial (rs-enumerate-devices lists them)")
        for c in calibration.cameras:
            if c.intrinsics is not None and c.width is not None and (int(c.width), int(c.height)) != (self.width, self.height):
                raise CalibrationError(f"camera {c.name!r}: the calibration's intrinsics belong to a {c.width}x{c.height} "
                                       f"stream, the rig streams {self.width}x{self.height}; stream at the calibrated "
                                       "size or re-run qdp calibrate at this one")
        self._align = rs.align(rs.stream.color) if align else None
        opener = open_camera or open_pipeline
        self._streams: dict[str, CameraStream] = {}
        self._scale: dict[str, float] = {}
        self._latest: dict[str, RGBDFrame] = {}
        self._stamps: dict[str, float] = {}
        self._frame_numbers: dict[str, int] = {}
        self.seq = 0
        self.closed = False
        try:
            for c in calibration.cameras:
                try:
                    stream = opener(rs, c, self.width, self.height, self.fps)
                    scale = float(stream.device.first_depth_sensor().get_depth_scale())
                except RuntimeError as e:
                    raise FrameError(f"camera {c.name!r} (serial {c.serial}): could not start its depth and colour "
                                     f"streams at {self.width}x{self.height} {self.fps} fps ({e}); check it is plugged "
                                     "into a USB 3 port, the serial in the calibration, and that no other program "
                                     "holds it") from e
                self._streams[c.name] = stream
                if not (np.isfinite(scale) and scale > 0):
                    raise FrameError(f"camera {c.name!r}: its depth sensor reports depth scale {scale}; expected "
                                     "a positive number of metres per unit (0.001 on a D435)")
                self._scale[c.name] = scale
            if start_timeout_s > 0:
                self.wait_for_frames(start_timeout_s)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------ frames
    def _stamp(self, frame, now: float) -> float:
        """``now`` less the frame's age where librealsense reports the (depth) frame's
        ``time_of_arrival`` (the host's system clock, ms; ages outside [0, 1) s are not trusted)."""
        rs = self.rs
        try:
            if frame.supports_frame_metadata(rs.frame_metadata_value.time_of_arrival):
                age = time.time() - frame.get_frame_metadata(rs.frame_metadata_value.time_of_arrival) / 1000.0
                if 0.0 <= age < 1.0:
                    return now - age
        except RuntimeError:
            pass
        return now

    def _convert(self, cam: CameraCalibration, fs) -> RGBDFrame | None:
        """An :class:`RGBDFrame` of a frameset, or None when it lacks depth or colour."""
        if self._align is not None:
            fs = self._align.process(fs)
        depth, color = fs.get_depth_frame(), fs.get_color_frame()
        if not depth or not color:
            return None
        d = np.asanyarray(depth.get_data()).copy()
        rgb = np.asanyarray(color.get_data()).copy()
        geometry = color if self._align is not None else depth
        K = cam.intrinsics if cam.intrinsics is not None else intrinsics_matrix(geometry.profile)
        if rgb.shape[:2] != d.shape:
            rgb = None
        try:
            return RGBDFrame(depth=d, intrinsics=np.asarray(K, dtype=np.float64),
                             cam_to_world=np.asarray(cam.cam_to_world, dtype=np.float64),
                             depth_scale=self._scale[cam.name], rgb=rgb, name=cam.name)
        except ValueError as e:
            raise FrameError(str(e)) from None

    def poll(self) -> list[str]:
        """Take every camera's newest frameset, if any; return the names of the cameras that had one."""
        if self.closed:
            raise FrameError("the RealSense rig is closed; make a new one")
        fresh = []
        for cam in self.calibration.cameras:
            stream = self._streams[cam.name]
            last = None
            for _ in range(MAX_DRAIN):
                fs = stream.poll_for_frames()
                if not fs:
                    break
                last = fs
            if last is None:
                continue
            now = time.monotonic()
            frame = self._convert(cam, last)
            if frame is None:
                continue
            self._latest[cam.name] = frame
            self._stamps[cam.name] = self._stamp(last.get_depth_frame(), now)
            self._frame_numbers[cam.name] = int(last.get_frame_number())
            fresh.append(cam.name)
        return fresh

    def read(self) -> FrameSet:
        """Each camera's latest frame and its stamp (module docstring); never blocks."""
        self.poll()
        self.seq += 1
        names = [n for n in self.cameras if n in self._latest]
        return FrameSet(tuple(self._latest[n] for n in names), tuple(self._stamps[n] for n in names), self.seq)

    def wait_for_frames(self, timeout_s: float = 5.0, interval_s: float = 0.01) -> FrameSet:
        """:meth:`read` until every camera has delivered a frame; :class:`FrameError` naming the
        silent ones after ``timeout_s``."""
        end = time.monotonic() + float(timeout_s)
        while True:
            fs = self.read()
            silent = [n for n in self.cameras if n not in self._latest]
            if not silent:
                return fs
            if time.monotonic() > end:
                raise FrameError(f"camera(s) {silent} delivered no frame in {timeout_s} s; check their USB 3 "
                                 "cables and the serials of the calibration")
            time.sleep(interval_s)

    def planner_frame(self, name: str, rgb: bool = True) -> RGBDFrame:
        """Camera ``name``'s latest frame, with its colour image (without it for ``rgb=False``)."""
        if name not in self.cameras:
            raise FrameError(f"no camera {name!r} in this rig (cameras: {list(self.cameras)})")
        self.poll()
        f = self._latest.get(name)
        if f is None:
            raise FrameError(f"camera {name!r} has delivered no frame yet; call wait_for_frames first")
        if not rgb:
            return replace(f, rgb=None)
        if f.rgb is None:
            raise FrameError(f"camera {name!r}: no colour image of the depth's size (stream with align=True)")
        return f

    def stamps(self) -> dict[str, float]:
        """``{camera: stamp of its latest frame}``, s (``time.monotonic``)."""
        return dict(self._stamps)

    @staticmethod
    def clock() -> float:
        """The loop's clock: ``time.monotonic()``, s — the stamps' clock."""
        return time.monotonic()

    # ------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Stop every pipeline (idempotent)."""
        if self.closed:
            return
        self.closed = True
        for s in self._streams.values():
            try:
                s.stop()
            except RuntimeError:
                pass

    def __enter__(self) -> "RealSenseRig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["CameraStream", "INSTALL_HINT", "RealSenseRig", "import_rs", "intrinsics_matrix", "open_pipeline"]
