"""``qdp calibrate`` (:mod:`qdp.robot.calibration`): eye-to-hand calibration of the static cameras
from a ChArUco board rendered on the simulated gripper, judged against the simulator's true
camera poses (which the calibration never sees)."""

from __future__ import annotations

import argparse
import builtins

import numpy as np
import pytest

from qdp.perception.frames import FrameSet
from qdp.perception.fusion import RGBDFrame
from qdp.robot.base import ArmState
from qdp.robot.calibration_file import CalibrationError, CameraCalibration, RigCalibration

CAMS = ("front", "rear", "left", "right")


class ContractArm:
    """Only the :class:`~qdp.robot.base.Arm` contract of an arm (no way through to the env)."""

    def __init__(self, arm):
        self._arm = arm
        self.period_s, self.realtime = arm.period_s, arm.realtime
        self.calls = 0

    def state(self):
        return self._arm.state()

    def command(self, cmd):
        self.calls += 1
        self._arm.command(cmd)

    def wait(self):
        self._arm.wait()

    def stop(self):
        self._arm.stop()


class ContractRig:
    """Only the :class:`~qdp.robot.base.Rig` contract; every frame's ``cam_to_world`` is a wrong
    pose (the calibration must not depend on it)."""

    def __init__(self, rig):
        self._rig = rig
        self.cameras = rig.cameras
        self.reads = 0

    def read(self):
        self.reads += 1
        fs = self._rig.read()
        for f in fs.frames:
            assert f.rgb is not None
        return fs

    def clock(self):
        return self._rig.clock()

    def planner_frame(self, name):
        raise AssertionError("calibration must not ask for the planner's frame")


@pytest.fixture(scope="module")
def sim_calibration(tmp_path_factory):
    pytest.importorskip("cv2")
    from qdp.robot.calibration import BoardSpec, calibrate, calibration_poses, sim_board
    from qdp.robot.sim import SimArm, SimRig
    from qdp.sim.env import AssemblyEnv

    board = BoardSpec()
    env = AssemblyEnv(furniture="one_leg", image_size=(480, 640), max_episode_steps=10 ** 7,
                      calibration_board=sim_board(board, folder=tmp_path_factory.mktemp("board")))
    arm = SimArm(env)
    arm.reset(seed=0)
    wrong = np.eye(4)
    wrong[:3, 3] = [0.3, -0.2, 1.0]  # a wrong pose in every frame: not to be read
    rig = SimRig(env, CAMS, rgb=True, calibration=RigCalibration(tuple(CameraCalibration(c, wrong) for c in CAMS)))
    a, r = ContractArm(arm), ContractRig(rig)
    calib, report = calibrate(a, r, board, calibration_poses(12, seed=0, board=board))
    truth = {c: env.camera_calibration(c)["cam_to_world"] for c in CAMS}  # read after the solve, to judge
    yield calib, report, truth, a, r
    env.close()


@pytest.mark.slow
def test_sim_calibration_recovers_every_camera(sim_calibration, tmp_path):
    from qdp.robot.calibration import pose_error

    calib, report, truth, arm, rig = sim_calibration
    assert calib.names == CAMS
    assert arm.calls > 0 and rig.reads == 12
    assert report["poses_reached"] == 12
    for c in CAMS:
        mm, deg = pose_error(calib.camera(c).cam_to_world, truth[c])
        assert mm < 2.0 and deg < 0.5, (c, mm, deg)
        r = calib.camera(c).residuals
        assert r["views"] >= 4
        assert r["reprojection_px_median"] < 0.5 and r["pose_residual_mm_median"] < 2.0, (c, r)
    path = calib.save(tmp_path / "rig.json")
    back = RigCalibration.load(path)
    assert back.names == CAMS
    for c in CAMS:
        np.testing.assert_allclose(back.camera(c).cam_to_world, calib.camera(c).cam_to_world, atol=1e-12)
        assert back.camera(c).residuals["views"] == calib.camera(c).residuals["views"]
    assert np.asarray(back.extra["board_in_tool"]).shape == (4, 4)


@pytest.mark.slow
def test_sim_board_mount_is_estimated(sim_calibration):
    from qdp.robot.calibration import BoardSpec, pose_error, sim_board_in_tool

    _, report, _, _, _ = sim_calibration
    mm, deg = pose_error(np.array(report["board_in_tool"]), sim_board_in_tool(BoardSpec()))
    assert mm < 2.0 and deg < 0.5


class StillArm:
    """An arm that is wherever it is told at once (the Arm contract, no simulator)."""

    period_s, realtime = 0.1, False

    def __init__(self):
        self.pos, self.quat = np.array([0.5, 0.0, 0.2]), np.array([0.0, 1.0, 0.0, 0.0])

    def state(self):
        return ArmState(0.0, np.zeros(7), np.zeros(7), self.pos.copy(), self.quat.copy(), np.zeros(6), 0.0)

    def command(self, cmd):
        from qdp.assembly.transforms import mat_to_quat

        self.pos, self.quat = np.asarray(cmd.pos, float), mat_to_quat(np.asarray(cmd.rot, float))

    def wait(self):
        pass

    def stop(self):
        pass


class BlankRig:
    """Cameras that see a grey wall (no board)."""

    cameras = ("front", "left")

    def __init__(self, rgb=True):
        self.rgb = rgb

    def read(self):
        K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
        fr = tuple(RGBDFrame(np.ones((240, 320), np.float32), K, np.eye(4),
                             rgb=np.full((240, 320, 3), 128, np.uint8) if self.rgb else None, name=c)
                   for c in self.cameras)
        return FrameSet(fr, (0.0,) * len(fr))

    def clock(self):
        return 0.0

    def planner_frame(self, name):
        raise AssertionError


def test_too_few_detections_is_a_clear_error():
    pytest.importorskip("cv2")
    from qdp.robot.calibration import BoardSpec, calibrate, calibration_poses

    with pytest.raises(CalibrationError, match=r"too few views of the board: \{'front': 0, 'left': 0\}"):
        calibrate(StillArm(), BlankRig(), BoardSpec(), calibration_poses(10, seed=1))


def test_frames_without_colour_are_refused():
    pytest.importorskip("cv2")
    from qdp.robot.calibration import BoardSpec, calibrate, calibration_poses

    with pytest.raises(CalibrationError, match="no colour image"):
        calibrate(StillArm(), BlankRig(rgb=False), BoardSpec(), calibration_poses(10, seed=1))


def test_missing_opencv_says_how_to_install(monkeypatch):
    from qdp.robot import calibration as C

    real = builtins.__import__

    def no_cv2(name, *a, **kw):
        if name == "cv2" or name.startswith("cv2."):
            raise ImportError("No module named 'cv2'")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_cv2)
    for call in (lambda: C.board_image(C.BoardSpec()),
                 lambda: C.detect_board(np.zeros((8, 8, 3), np.uint8), np.eye(3), C.BoardSpec()),
                 lambda: C.calibrate(StillArm(), BlankRig(), C.BoardSpec(), C.calibration_poses(10))):
        with pytest.raises(RuntimeError, match=r"pip install 'qdp\[calib\]'.*opencv-python-headless==5\.1\.0\.95"):
            call()


def test_detect_board_on_a_synthetic_view():
    """The board image warped by a known pose is found at that pose (no simulator)."""
    cv2 = pytest.importorskip("cv2")
    from qdp.assembly.transforms import make_pose, rot_x
    from qdp.robot.calibration import BoardSpec, board_image, detect_board, pose_error

    spec = BoardSpec()
    ppm = 4000.0
    img = board_image(spec, ppm)
    H, W = 480, 640
    K = np.array([[600.0, 0, (W - 1) / 2], [0, 600.0, (H - 1) / 2], [0, 0, 1]])
    T = make_pose(np.array([-0.08, -0.06, 0.5]), rot_x(0.4))  # board -> camera
    # board-image pixel (u, v) -> board point ((u + 0.5) / ppm - margin, ...) -> camera pixel: a homography
    m = spec.margin
    S = np.array([[1 / ppm, 0, 0.5 / ppm - m], [0, 1 / ppm, 0.5 / ppm - m], [0, 0, 1]])
    Hm = K @ np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]]) @ S
    view = cv2.warpPerspective(img, Hm, (W, H), flags=cv2.INTER_LINEAR, borderValue=90)
    d = detect_board(np.repeat(view[..., None], 3, axis=2), K, spec)
    assert d is not None and d.n_corners == spec.n_corners
    mm, deg = pose_error(d.T_cam_board, T)
    assert mm < 5.0 and deg < 1.5 and d.reprojection_px < 0.5  # one view of a small board: depth is loose
    assert detect_board(np.full((H, W, 3), 128, np.uint8), K, spec) is None


def test_poses_are_diverse_and_seeded():
    from qdp.robot.calibration import calibration_poses

    P = calibration_poses(12, seed=3)
    assert P.shape == (12, 4, 4)
    np.testing.assert_array_equal(P, calibration_poses(12, seed=3))
    assert not np.allclose(P, calibration_poses(12, seed=4))
    for T in P:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        tilt = np.degrees(np.arccos(-T[2, 2]))  # the tool's z from straight down
        assert 10 < tilt < 40
    yaw = np.degrees(np.arctan2(P[:, 1, 0], P[:, 0, 0]))
    assert np.ptp(yaw) > 150  # the board shown all around
    with pytest.raises(ValueError, match="at least 3 poses"):
        calibration_poses(2)


def test_board_spec_parse():
    from qdp.robot.calibration import BoardSpec

    b = BoardSpec.parse("7x5,0.03,0.022,DICT_5X5_100")
    assert (b.squares_x, b.squares_y, b.square_length, b.marker_length, b.dictionary) == (7, 5, 0.03, 0.022, "DICT_5X5_100")
    with pytest.raises(ValueError, match="expected"):
        BoardSpec.parse("seven")
    with pytest.raises(ValueError, match="marker length"):
        BoardSpec(marker_length=0.05)


def test_scene_without_board_is_unchanged():
    from qdp.assembly.furniture import get_furniture
    from qdp.sim.robots import get_robot
    from qdp.sim.scene import build_scene_xml

    spec, robot = get_furniture("one_leg"), get_robot("panda")
    xml = build_scene_xml(spec, robot)
    assert xml == build_scene_xml(spec, robot, calibration_board=None)
    assert "calibration_board" not in xml


def test_cli_parser():
    from qdp.cli import calibrate

    p = argparse.ArgumentParser()
    calibrate.add_parser(p.add_subparsers(dest="command"))
    a = p.parse_args(["calibrate", "--out", "x/cal.json"])
    assert (a.arm, a.rig, a.poses, a.seed, a.board, a.report) == ("sim", "sim", 12, 0, None, None)
    assert a.func.__name__ == "_cmd_calibrate"
    with pytest.raises(SystemExit):
        p.parse_args(["calibrate", "--arm", "franka"])  # not an arm qdp calibrate drives
    a = p.parse_args(["calibrate", "--arm", "kinova_gen3"])  # the hardware path; its rig is checked when it runs
    with pytest.raises(ValueError, match="--arm kinova_gen3 --rig realsense"):
        a.func(a)
    a = p.parse_args(["calibrate", "--arm", "kinova_gen3", "--rig", "realsense"])
    with pytest.raises(ValueError, match="--cameras-file"):
        a.func(a)
