"""RealSenseRig over pyrealsense2's software device: frames made by us (and rendered by the
simulator) go through the real library — the syncer's framesets, rs.align, frame data, stream
profile intrinsics, the depth sensor's depth scale — and come out of the rig's FrameSet.

What this does not exercise: rs.pipeline / rs.config (device selection by serial, stream
negotiation), USB transport, the D435's own depth and colour geometry (here identical intrinsics and
identity extrinsics), auto-exposure, frame drops under load."""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest

from qdp.perception.frames import FrameError, check_frames
from qdp.robot.calibration_file import CalibrationError, CameraCalibration, RigCalibration

UNIT = 1e-4  # m per raw depth unit fed to the software device (a D435 supports 0.1 mm)


def _rs():
    return pytest.importorskip("pyrealsense2")


class SoftwareCamera:
    """One D435 stand-in: a software device with a depth (z16) and a colour (rgb8) sensor, matched
    into framesets by an rs.syncer (what a pipeline does inside), fed with numpy images."""

    def __init__(self, serial: str, K, width: int, height: int, fps: int = 30, depth_unit: float = UNIT):
        rs = self.rs = _rs()
        self.W, self.H, self.fps = width, height, fps
        sd = self.device = rs.software_device()
        sd.register_info(rs.camera_info.serial_number, serial)
        sd.register_info(rs.camera_info.name, "Software D435")
        self.depth_sensor, self.color_sensor = sd.add_sensor("Stereo Module"), sd.add_sensor("RGB Camera")
        self.depth_profile = self.depth_sensor.add_video_stream(self._stream(rs.stream.depth, 0, 2, rs.format.z16, K), True)
        self.depth_sensor.add_read_only_option(rs.option.depth_units, depth_unit)
        self.color_profile = self.color_sensor.add_video_stream(self._stream(rs.stream.color, 1, 3, rs.format.rgb8, K), True)
        ex = rs.extrinsics()
        ex.rotation, ex.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
        self.depth_profile.register_extrinsics_to(self.color_profile, ex)
        sd.create_matcher(rs.matchers.dlr_c)
        self.sync = rs.syncer()
        for s, p in ((self.depth_sensor, self.depth_profile), (self.color_sensor, self.color_profile)):
            s.open(p)
            s.start(self.sync)
        self.n = 0
        self.stopped = False

    def _stream(self, kind, uid, bpp, fmt, K):
        rs = self.rs
        it = rs.intrinsics()
        it.width, it.height = self.W, self.H
        it.fx, it.fy, it.ppx, it.ppy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        it.model, it.coeffs = rs.distortion.none, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt, vs.intrinsics = \
            kind, 0, uid, self.W, self.H, self.fps, bpp, fmt, it
        return vs

    def feed(self, depth_u16: np.ndarray, rgb: np.ndarray, arrived_s_ago: float | None = None) -> None:
        """One depth + colour pair, stamped as frame ``n`` of the device (and, if given, with a
        ``time_of_arrival`` that many seconds ago). The syncer lets the very first frame through
        alone (before it has seen the other stream), so the first pair is fed twice: the rig skips
        the lone frame and keeps the matched pair."""
        if arrived_s_ago is not None:
            toa = int(round(time.time() * 1000 - arrived_s_ago * 1000))
            for s in (self.depth_sensor, self.color_sensor):
                s.set_metadata(self.rs.frame_metadata_value.time_of_arrival, toa)
        for _ in range(2 if self.n == 0 else 1):
            self._feed(depth_u16, rgb)

    def _feed(self, depth_u16: np.ndarray, rgb: np.ndarray) -> None:
        rs = self.rs
        t = self.n * 1000.0 / self.fps
        for sensor, profile, data, bpp in ((self.depth_sensor, self.depth_profile, depth_u16, 2),
                                           (self.color_sensor, self.color_profile, rgb, 3)):
            f = rs.software_video_frame()
            f.pixels = np.ascontiguousarray(data)
            f.bpp, f.stride, f.timestamp, f.frame_number = bpp, self.W * bpp, t, self.n
            f.domain = rs.timestamp_domain.hardware_clock
            f.profile = profile.as_video_stream_profile()
            sensor.on_video_frame(f)
        self.n += 1

    def stop(self) -> None:
        if not self.stopped:
            for s in (self.depth_sensor, self.color_sensor):
                s.stop()
                s.close()
            self.stopped = True

    def stream(self):
        from qdp.robot.realsense import CameraStream

        return CameraStream(self.sync.poll_for_frames, self.device, self.stop)


def to_raw(depth_m: np.ndarray, unit: float = UNIT) -> np.ndarray:
    """Float metres (0 / NaN: no depth) to uint16 raw units."""
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(depth_m) & (depth_m > 0), np.round(depth_m / unit), 0).astype(np.uint16)


def make_rig(cams: dict[str, SoftwareCamera], poses: dict[str, np.ndarray], align: bool = True, intrinsics=None):
    from qdp.robot.realsense import RealSenseRig

    cal = RigCalibration(tuple(CameraCalibration(n, poses[n], None if intrinsics is None else intrinsics[n], f"sn-{n}")
                               for n in cams))
    first = next(iter(cams.values()))
    return RealSenseRig(cal, first.W, first.H, first.fps, align=align, start_timeout_s=0,
                        open_camera=lambda rs, c, w, h, fps: cams[c.name].stream())


def feed_and_read(rig, cam: SoftwareCamera, depth, rgb, settle_s: float = 0.01, arrived_s_ago=None):
    cam.feed(depth, rgb, arrived_s_ago)
    time.sleep(settle_s)  # the syncer matches on its own thread
    return rig.read()


# ---------------------------------------------------------------- without the simulator (fast)

K_SYN = np.array([[60.0, 0, 39.5], [0, 61.0, 29.5], [0, 0, 1]])


def _synthetic(H=60, W=80, seed=0):
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W]
    depth = 0.6 + 0.002 * u + 0.001 * v  # a slanted plane, m
    depth[20:35, 30:50] = 0.45          # a box in front of it
    depth[5:8, 5:8] = 0.0               # no measurement
    return depth, rng.integers(0, 256, (H, W, 3), dtype=np.uint8)


def test_missing_pyrealsense2_says_how_to_install(monkeypatch):
    from qdp.robot.realsense import RealSenseRig

    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import pyrealsense2 -> ImportError
    cal = RigCalibration((CameraCalibration("front", np.eye(4), None, "1"),))
    with pytest.raises(ImportError) as e:
        RealSenseRig(cal)
    assert "pip install pyrealsense2" in str(e.value) and "libusb-1.0-0" in str(e.value)


def test_unaligned_depth_is_the_fed_depth_and_intrinsics():
    depth, rgb = _synthetic()
    cam = SoftwareCamera("1", K_SYN, 80, 60)
    with make_rig({"front": cam}, {"front": np.eye(4)}, align=False) as rig:
        fs = feed_and_read(rig, cam, to_raw(depth), rgb)
        f = fs.by_name("front")
        assert f.depth.dtype == np.uint16 and f.depth.shape == (60, 80)
        assert f.depth_scale == pytest.approx(UNIT, rel=1e-6)  # from the depth sensor's depth_units
        np.testing.assert_array_equal(f.depth, to_raw(depth))
        z = f.metric_depth()
        assert np.all(np.abs(z - depth)[depth > 0] <= UNIT / 2 + 1e-6)  # within the unit
        np.testing.assert_allclose(f.intrinsics, K_SYN, atol=1e-4)  # from the stream profile
        np.testing.assert_array_equal(f.rgb, rgb)
    assert cam.stopped  # close() stopped the camera


def test_aligned_depth_keeps_the_fed_depth():
    depth, rgb = _synthetic()
    cam = SoftwareCamera("1", K_SYN, 80, 60)
    with make_rig({"front": cam}, {"front": np.eye(4)}) as rig:
        f = feed_and_read(rig, cam, to_raw(depth), rgb).by_name("front")
        _check_aligned(f, depth, rgb, K_SYN)
        assert rig.planner_frame("front") is f
        assert rig.planner_frame("front", rgb=False).rgb is None
        with pytest.raises(FrameError, match="no camera 'top'"):
            rig.planner_frame("top")


def _check_aligned(f, depth, rgb, K):
    """rs.align with identical intrinsics and identity extrinsics: the pixels it fills carry the
    fed depth (to the unit) but for a few at depth edges; a few pixels are left empty (0) and a
    few next to fed ones filled. Measured with pyrealsense2 2.59.1 on the one_leg render: 6.5 %
    empty, 3 % changed at edges."""
    raw = to_raw(depth)
    valid = raw > 0
    out = f.depth
    assert out.dtype == np.uint16 and out.shape == raw.shape
    filled = valid & (out > 0)
    assert filled.sum() >= 0.85 * valid.sum()
    exact = np.abs(f.metric_depth() - depth) <= UNIT / 2 + 1e-6
    assert (exact & filled).sum() >= 0.95 * filled.sum()
    invented = ~valid & (out > 0)  # next to fed pixels, where alignment spreads a pixel's footprint
    assert invented.sum() <= 0.02 * out.size, invented.mean()
    np.testing.assert_array_equal(f.rgb, rgb)
    np.testing.assert_allclose(f.intrinsics, K, atol=1e-4)


def test_calibration_intrinsics_override_the_device():
    depth, rgb = _synthetic()
    cam = SoftwareCamera("1", K_SYN, 80, 60)
    K_cal = K_SYN + np.array([[1.5, 0, 0.3], [0, 1.2, -0.2], [0, 0, 0]])
    with make_rig({"front": cam}, {"front": np.eye(4)}, intrinsics={"front": K_cal}) as rig:
        np.testing.assert_allclose(feed_and_read(rig, cam, to_raw(depth), rgb).frames[0].intrinsics, K_cal)
    from qdp.robot.realsense import RealSenseRig

    bad = RigCalibration((CameraCalibration("front", np.eye(4), K_cal, "1", width=160, height=120),))
    with pytest.raises(CalibrationError, match="160x120"):
        RealSenseRig(bad, 80, 60, open_camera=lambda *a: pytest.fail("must not open a camera"))


def test_stamps_monotonic_and_a_silent_camera_keeps_its_stamp():
    depth, rgb = _synthetic()
    cams = {"front": SoftwareCamera("1", K_SYN, 80, 60), "rear": SoftwareCamera("2", K_SYN, 80, 60)}
    with make_rig(cams, {"front": np.eye(4), "rear": np.eye(4)}) as rig:
        assert rig.read().frames == ()  # nothing fed yet: no frame, no stamp
        stamps = []
        for _ in range(4):
            for c in cams.values():
                c.feed(to_raw(depth), rgb)
            time.sleep(0.01)
            fs = rig.read()
            assert fs.names == ("front", "rear")
            stamps.append(fs.stamps)
            assert max(fs.stamps) <= rig.clock()
        s = np.array(stamps)
        assert np.all(np.diff(s, axis=0) > 0)  # strictly increasing, per camera
        check_frames(fs, rig.clock(), max_age_s=0.25)
        # the rear camera stops; the front one goes on
        rear_stamp = fs.stamps[1]
        time.sleep(0.08)
        fs = feed_and_read(rig, cams["front"], to_raw(depth), rgb)
        assert fs.stamps[1] == rear_stamp and fs.stamps[0] > rear_stamp + 0.05
        assert fs.seq == 6
        check_frames(fs, rig.clock(), cameras=["front"], max_age_s=0.05)
        with pytest.raises(FrameError, match="'rear'.*stopped delivering"):
            check_frames(fs, rig.clock(), max_age_s=0.05)


def test_stamp_is_the_arrival_time_on_the_monotonic_clock():
    depth, rgb = _synthetic()
    cam = SoftwareCamera("1", K_SYN, 80, 60)
    with make_rig({"front": cam}, {"front": np.eye(4)}) as rig:
        t_fed = rig.clock()
        fs = feed_and_read(rig, cam, to_raw(depth), rgb, settle_s=0.05)
        # without arrival metadata (a software frame has none): when read() got it
        assert t_fed + 0.04 <= fs.stamps[0] <= rig.clock()
        t_fed = rig.clock()
        fs = feed_and_read(rig, cam, to_raw(depth), rgb, arrived_s_ago=0.08, settle_s=0.05)
        assert abs(fs.stamps[0] - (t_fed - 0.08)) < 0.02  # librealsense's time_of_arrival, moved to monotonic


def test_start_waits_for_first_frames_and_stops_on_silence():
    from qdp.robot.realsense import RealSenseRig

    depth, rgb = _synthetic()
    cams = {"front": SoftwareCamera("1", K_SYN, 80, 60), "rear": SoftwareCamera("2", K_SYN, 80, 60)}
    cams["front"].feed(to_raw(depth), rgb)
    cal = RigCalibration((CameraCalibration("front", np.eye(4), None, "1", width=80, height=60),
                          CameraCalibration("rear", np.eye(4), None, "2", width=80, height=60)))
    with pytest.raises(FrameError, match=r"\['rear'\] delivered no frame"):
        RealSenseRig(cal, open_camera=lambda rs, c, w, h, fps: cams[c.name].stream(), start_timeout_s=0.2)
    assert cams["front"].stopped and cams["rear"].stopped  # both stopped again
    cam = SoftwareCamera("3", K_SYN, 80, 60)
    cam.feed(to_raw(depth), rgb)
    one = RigCalibration((CameraCalibration("front", np.eye(4), None, "3", width=80, height=60),))
    asked = []

    def opener(rs, c, w, h, fps):
        asked.append((c.serial, w, h, fps))
        return cam.stream()

    with RealSenseRig(one, open_camera=opener, start_timeout_s=2) as rig:
        assert asked == [("3", 80, 60, 30)]  # the calibration's stream size
        assert rig.read().names == ("front",)


def test_wait_for_frames_names_the_silent_camera():
    depth, rgb = _synthetic()
    cams = {"front": SoftwareCamera("1", K_SYN, 80, 60), "rear": SoftwareCamera("2", K_SYN, 80, 60)}
    with make_rig(cams, {"front": np.eye(4), "rear": np.eye(4)}) as rig:
        cams["front"].feed(to_raw(depth), rgb)
        with pytest.raises(FrameError, match=r"\['rear'\] delivered no frame"):
            rig.wait_for_frames(timeout_s=0.1)
        cams["rear"].feed(to_raw(depth), rgb)
        assert rig.wait_for_frames(timeout_s=1.0).names == ("front", "rear")


# ---------------------------------------------------------------- frames rendered by the simulator

@pytest.mark.slow
def test_simulated_frames_through_the_library(one_leg_env):
    env = one_leg_env
    env.reset(seed=0)
    renders = {n: env.render_camera(n) for n in ("front", "rear")}
    H, W = renders["front"].depth.shape
    cams = {n: SoftwareCamera(f"sn-{n}", r.intrinsics, W, H) for n, r in renders.items()}
    with make_rig(cams, {n: r.cam_to_world for n, r in renders.items()}) as rig:
        for n, c in cams.items():
            c.feed(to_raw(renders[n].depth), renders[n].rgb)
        fs = rig.wait_for_frames(timeout_s=2.0)
        check_frames(fs, rig.clock())
        for n, r in renders.items():
            f = fs.by_name(n)
            _check_aligned(f, r.depth, r.rgb, r.intrinsics)
            np.testing.assert_array_equal(f.cam_to_world, r.cam_to_world)
        # the fused cloud of the rig's frames lies where the simulator's frames put it
        from qdp.perception.fusion import RGBDFrame, fuse

        ours = fuse(list(fs.frames)).points
        truth = fuse([RGBDFrame(r.depth, r.intrinsics, r.cam_to_world, name=n) for n, r in renders.items()]).points
        assert len(ours) >= 0.85 * len(truth)
        from pykdtree.kdtree import KDTree

        dist, _ = KDTree(truth.astype(np.float64)).query(ours.astype(np.float64), k=1)
        assert np.mean(dist < 0.005) > 0.97, np.mean(dist < 0.005)  # within 5 mm of the simulator's surface
