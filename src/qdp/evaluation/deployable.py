"""Where the low level's cloud comes from: the paper's protocol (``synthetic``) or a rig (``rendered``).

One setting, the same in every command that runs a policy (``qdp eval``, ``eval-hierarchy``,
``demo``, ``collect-states`` and the benchmarks built on them):

* ``synthetic`` — the paper's simulation protocol (its Table 1): the encoder's cloud is composed
  from the simulator's true part poses (:class:`~qdp.perception.SyntheticCloud`), so the
  policy's observation carries them.
* ``rendered`` — the deployable path: the simulator's four static depth cameras (front, rear,
  left, right) are the rig (:class:`SimCameras`, depth only, no segmentation), and the policy
  sees only a *rig observation* (:mod:`qdp.perception.frames`: proprioception, time-stamped
  calibrated frames, the fixture's calibrated pose), made by :class:`RigObserver` outside the
  policy. The cloud is the rig pipeline's (:class:`~qdp.perception.frames.RigCloud`,
  :func:`qdp.perception.realrig.preprocess`), exactly as on a real rig. The simulator's truth
  goes only to the judge and to the estimation diagnostics of the records.

In simulation the loop runs on simulated time: a frame is stamped with the simulator's clock when
it is rendered, and the freshness check compares with the same clock.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from qdp.perception.frames import DEFAULT_MAX_AGE_S, FrameError, FrameSet, RigCloud, check_frames
from qdp.perception.fusion import RGBDFrame
from qdp.perception.realrig import PipelineConfig
from qdp.perception.rendered import STATIC_CAMERAS, simulation_pipeline
from qdp.perception.synthetic import SyntheticCloud

CLOUDS = ("synthetic", "rendered")
"""The cloud sources (module docstring)."""

PROPRIOCEPTION = ("ee_pos", "ee_quat", "ee_vel", "gripper_width", "joint_pos", "joint_vel")
"""What the rig observation keeps of ``obs["robot"]``: what the arm's own sensors report."""


def check_cloud(cloud: str) -> str:
    if cloud not in CLOUDS:
        raise ValueError(f"unknown cloud source {cloud!r}; choose synthetic (the paper's protocol: clouds "
                         f"composed from the simulator's part poses) or rendered (the deployable path: "
                         f"the four depth cameras through the rig pipeline)")
    return cloud


class SimCameras:
    """The simulated rig: a :class:`~qdp.perception.frames.FrameSource` over an environment's
    static cameras, rendering depth only (no RGB, no segmentation labels: a rig has none).

    Args:
        env: an :class:`qdp.sim.env.AssemblyEnv` (or a wrapper of one); its ``image_size``
            is the frames' resolution (320x240 by default, a D435 depth stream's binned mode).
        cameras: the cameras to deliver.

    ``read()`` renders the current state; each frame is stamped with the simulator's time (s).
    """

    def __init__(self, env, cameras=STATIC_CAMERAS):
        self._env = getattr(env, "unwrapped", env)
        self.cameras = tuple(cameras)
        if not self.cameras:
            raise ValueError("SimCameras needs at least one camera")
        model = self._env.sim.model
        known = [model.camera(i).name for i in range(model.ncam)]
        bad = [c for c in self.cameras if c not in known]
        if bad:
            raise ValueError(f"unknown cameras {bad}; this scene has {known}")
        self._seq = 0

    def clock(self) -> float:
        """The loop's clock in simulation: simulated time, s."""
        return float(self._env.sim.data.time)

    def read(self) -> FrameSet:
        now = self.clock()
        frames = []
        for name in self.cameras:
            fr = self._env.render_camera(name, rgb=False, segmentation=False)
            frames.append(RGBDFrame(depth=fr.depth, intrinsics=fr.intrinsics, cam_to_world=fr.cam_to_world, name=name))
        self._seq += 1
        return FrameSet(tuple(frames), tuple(now for _ in frames), self._seq)


class RigObserver:
    """Makes the policy's rig observation from the environment's: the episode runner's observer
    (:func:`qdp.rollout.runner.run_episodes`).

    Args:
        source: the rig's frame source (:class:`SimCameras`, or a real rig's).
        clock: the loop's clock, s (default ``source.clock``).
        max_age_s: oldest frame accepted (:func:`~qdp.perception.frames.check_frames`).

    ``observe(obs)`` keeps :data:`PROPRIOCEPTION` of ``obs["robot"]`` and the fixture's pose
    ``stabilize_target`` (rig configuration), reads the frames and checks them (raising
    :class:`~qdp.perception.frames.FrameError`, a safe stop, on a stale, missing or empty frame).
    Nothing else of ``obs`` is passed on.
    """

    def __init__(self, source, clock: Callable[[], float] | None = None, max_age_s: float = DEFAULT_MAX_AGE_S):
        self.source = source
        self.clock = clock or source.clock
        self.max_age_s = float(max_age_s)

    def __call__(self, obs: dict) -> dict:
        r = obs["robot"]
        try:
            fs = self.source.read()
        except ValueError as e:  # a frame the source could not make (bad calibration, bad image)
            if isinstance(e, FrameError):
                raise
            raise FrameError(f"the rig's frames are unusable: {e}") from None
        now = float(self.clock())
        check_frames(fs, now, self.source.cameras, self.max_age_s)
        return {"robot": {k: np.array(r[k], copy=True) for k in PROPRIOCEPTION if k in r},
                "time": now, "frames": fs,
                "stabilize_target": np.array(obs["stabilize_target"], copy=True)}


def observer_factory(cloud: str, cameras=STATIC_CAMERAS) -> Callable[[object], RigObserver] | None:
    """``make(env)`` of the runner's observers for a cloud source (None for ``synthetic``: the
    policy sees the environment's observation)."""
    if check_cloud(cloud) == "synthetic":
        return None
    return lambda env: RigObserver(SimCameras(env, cameras))


def rig_pipeline(n_points: int, table: bool) -> PipelineConfig:
    """The simulated rig's pipeline settings for a model trained on clouds with (``table``) or
    without the work table and its corner fixture: the scene box, 5 mm voxels, outlier removal,
    FPS to ``n_points``; when the model never saw them, the plane removed by RANSAC and the
    fixture's calibrated walls cut out (:func:`~qdp.perception.rendered.fixture_boxes`; left in,
    the shipped encoder takes the fixture's corner for a leg a decimetre away)."""
    return simulation_pipeline(n_points, remove_plane=not table)


def cloud_source(cloud: str, spec, n_points: int, table: bool, shape_variant: str | None = None, seed: int = 0,
                 robot: str = "panda"):
    """The policy's :class:`~qdp.perception.types.CloudSource` for a cloud setting (``robot``: whose
    gripper a synthetic cloud draws)."""
    if check_cloud(cloud) == "synthetic":
        return SyntheticCloud(spec, n_points=n_points, table=table, shape_variant=shape_variant, seed=seed,
                              robot=robot)
    return RigCloud(rig_pipeline(n_points, table), n_points)


__all__ = ["CLOUDS", "PROPRIOCEPTION", "RigObserver", "SimCameras", "check_cloud", "cloud_source", "observer_factory",
           "rig_pipeline"]
