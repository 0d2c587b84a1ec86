"""The simulator behind the arm and rig contracts (:mod:`qdp.robot.base`), on simulated time.

:class:`SimArm` drives an :class:`~qdp.sim.env.AssemblyEnv` by tool-pose targets: ``command``
stores the target, ``wait`` runs one control period of the simulator toward it (0.1 s at the
env's 10 Hz) and advances the simulated clock. :class:`SimRig` renders the env's static depth
cameras (``front``, ``rear``, ``left``, ``right``: the paper's four D435) with their calibration,
stamped with the simulated clock — the same frames as :class:`~qdp.evaluation.deployable.SimCameras`
(depth only, no segmentation labels: a rig has none), optionally with colour (for ``qdp
calibrate``).

The simulator's truth (part poses, thread states) stays inside: the loop gets
:class:`~qdp.robot.base.ArmState` and frames only. :meth:`SimArm.judge_obs` hands the env's full
observation to a *judge* (the success predicates of a simulated run's record) and to nothing
else; :meth:`SimRig.planner_frame` returns the planner camera's colour image together with the
simulator's instance masks, the stand-in for SAM 2's masks in simulation (the planner drops their
labels; on a real rig a segmenter of pixels makes the masks).
"""

from __future__ import annotations

import numpy as np

from qdp.evaluation.deployable import SimCameras
from qdp.perception.frames import FrameSet
from qdp.perception.fusion import RGBDFrame
from qdp.perception.rendered import STATIC_CAMERAS
from qdp.robot.base import ArmError, ArmState, ToolCommand
from qdp.robot.calibration_file import CameraCalibration, RigCalibration


class SimArm:
    """An :class:`~qdp.robot.base.Arm` over a simulated environment (module docstring).

    Args:
        env: an :class:`~qdp.sim.env.AssemblyEnv` (or a wrapper of one), absolute actions;
            make it with ``max_episode_steps`` large enough for a whole run.

    Call :meth:`reset` (a seeded scene) before the first ``state``.
    """

    realtime = False

    def __init__(self, env):
        self.env = env
        self.u = getattr(env, "unwrapped", env)
        if getattr(self.u, "action_mode", "absolute") != "absolute" or getattr(self.u, "rotation", "rot6d") != "rot6d":
            raise ValueError("SimArm streams absolute tool poses: make the env with action_mode='absolute', rotation='rot6d'")
        self.period_s = 1.0 / float(self.u.sim.config.control_hz)
        self._obs: dict | None = None
        self._target: ToolCommand | None = None
        self._grip = -1.0
        self.stopped = False
        self.steps = 0
        self.last_info: dict = {}

    def reset(self, seed: int, options: dict | None = None) -> None:
        """A new seeded scene; the arm holds where it starts, gripper open."""
        self._obs, _ = self.env.reset(seed=seed, options=options)
        self._target, self._grip, self.stopped, self.steps = None, -1.0, False, 0

    def attach(self, obs: dict, grip: float = -1.0) -> None:
        """Continue from the env as it is (``obs`` its latest observation), e.g. after a scripted
        prefix; ``grip`` the gripper command being held (> 0: closed on a part)."""
        self._obs, self._target, self._grip, self.stopped, self.steps = obs, None, float(grip), False, 0

    def _require(self) -> dict:
        if self._obs is None:
            raise ArmError("SimArm.reset(seed) must be called before the arm is used")
        return self._obs

    def state(self) -> ArmState:
        r = self._require()["robot"]
        return ArmState(float(self.u.sim.data.time), np.array(r["joint_pos"]), np.array(r["joint_vel"]),
                        np.array(r["ee_pos"]), np.array(r["ee_quat"]), np.array(r["ee_vel"]),
                        float(np.asarray(r["gripper_width"]).reshape(-1)[0]))

    def command(self, cmd: ToolCommand) -> None:
        self._require()
        if self.stopped:
            raise ArmError("the arm was stopped; reset it before commanding again")
        self._target, self._grip = cmd, float(cmd.grip)

    def wait(self) -> None:
        """One control period toward the last target (holding the start pose if none was given)."""
        self._require()
        if self._target is None:
            self._target = ToolCommand.hold(self.state(), self._grip)
        self._obs, _, _, _, info = self.env.step(self._target.action())
        self.last_info = info
        self.steps += 1
        if info.get("sim_unstable"):
            raise ArmError("the simulation went unstable; the run is stopped")

    def stop(self) -> None:
        """Hold the current tool pose with the gripper as it is (nothing held is dropped); every
        later ``wait`` keeps holding."""
        if self._obs is None:
            return
        self._target = ToolCommand.hold(self.state(), self._grip)
        self.stopped = True

    def judge_obs(self) -> dict:
        """The env's full observation (privileged): for the judge of a simulated run only."""
        return self._require()


class SimRig:
    """A :class:`~qdp.robot.base.Rig` over the env's static cameras (module docstring).

    Args:
        env: the :class:`~qdp.sim.env.AssemblyEnv` the :class:`SimArm` drives; its
            ``image_size`` is the frames' resolution.
        cameras: the rig's cameras.
        rgb: also render colour into every frame (``qdp calibrate``); the policy's frames need
            depth only.
        calibration: a :class:`~qdp.robot.calibration_file.RigCalibration` whose camera poses
            replace the simulator's (a calibration made by ``qdp calibrate``); default the
            simulator's exact poses.
    """

    def __init__(self, env, cameras=STATIC_CAMERAS, rgb: bool = False, calibration: RigCalibration | None = None):
        self._cams = SimCameras(env, cameras)
        self._env = self._cams._env
        self.cameras = self._cams.cameras
        self.rgb = bool(rgb)
        self.calibration = calibration
        if calibration is not None:
            missing = [c for c in self.cameras if c not in calibration.names]
            if missing:
                raise ValueError(f"the calibration has no camera {missing} (it has {list(calibration.names)})")
        self._seq = 0

    def clock(self) -> float:
        return self._cams.clock()

    def _pose(self, name: str, sim_pose: np.ndarray) -> np.ndarray:
        return sim_pose if self.calibration is None else self.calibration.camera(name).cam_to_world

    def read(self) -> FrameSet:
        now = self.clock()
        frames = []
        for name in self.cameras:
            fr = self._env.render_camera(name, rgb=self.rgb, segmentation=False)
            frames.append(RGBDFrame(depth=fr.depth, intrinsics=fr.intrinsics, cam_to_world=self._pose(name, fr.cam_to_world),
                                    rgb=fr.rgb if self.rgb else None, name=name))
        self._seq += 1
        return FrameSet(tuple(frames), tuple(now for _ in frames), self._seq)

    def planner_frame(self, name: str, rgb: bool = True):
        """The planner camera's frame: colour, depth, calibration and, in simulation, the
        instance masks standing in for SAM 2's (module docstring)."""
        fr = self._env.render_camera(name, rgb=rgb)
        if self.calibration is not None and name in self.calibration.names:
            fr.cam_to_world = self.calibration.camera(name).cam_to_world
        return fr

    def sim_calibration(self) -> RigCalibration:
        """The simulator's exact camera poses and intrinsics and the fixture's pose, as a
        calibration file would hold them (``--calibration sim``)."""
        H, W = self._env.image_size
        cams = []
        for name in self.cameras:
            c = self._env.camera_calibration(name)
            cams.append(CameraCalibration(name, c["cam_to_world"], c["intrinsics"], None, int(W), int(H)))
        return RigCalibration(tuple(cams), np.array(self._env._stabilize_target, dtype=np.float64), method="simulator")


__all__ = ["SimArm", "SimRig"]
