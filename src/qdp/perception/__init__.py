"""Point-cloud observations: synthetic scene clouds, rendered depth clouds, the real rig.

Every source produces a :class:`PointCloud` (``points (N, 3)`` float32 world metres,
``labels (N,)`` int16: 0 table, ``1 + i`` part ``i``, ``1 + P`` robot, -1 unknown) through the
:class:`CloudSource` contract ``cloud(obs) -> PointCloud``:

* :class:`SyntheticCloud` — mesh samples moved by part poses, plus table and gripper (training);
  the part meshes load through trimesh (:mod:`~qdp.perception.meshes`), the robot hand is a
  data file (:mod:`~qdp.perception.hand`), so perception never builds a simulator;
* :class:`RenderedCloud` — the simulator's depth cameras through the real-rig pipeline;
* :func:`preprocess` — K calibrated RGB-D frames (files or RealSense) to an N-point cloud.

Down-sampling (:mod:`~qdp.perception.sampling`) is batched torch, CPU or GPU; the training-time
augmentation, with hidden-point removal, is :class:`~qdp.perception.augment.CloudAugment`.
"""

from qdp.perception.fusion import RGBDFrame, fuse
from qdp.perception.realrig import PipelineConfig, load_frames, preprocess, write_frames
from qdp.perception.rendered import RenderedCloud, frames_from_env, simulation_pipeline
from qdp.perception.sampling import (
    chamfer_distance,
    farthest_point_sample,
    gather_points,
    random_sample,
    voxel_downsample,
)
from qdp.perception.synthetic import SyntheticCloud, scene_box
from qdp.perception.types import CloudSource, PointCloud

__all__ = [
    "CloudSource",
    "PipelineConfig",
    "PointCloud",
    "RGBDFrame",
    "RenderedCloud",
    "SyntheticCloud",
    "chamfer_distance",
    "farthest_point_sample",
    "frames_from_env",
    "fuse",
    "gather_points",
    "load_frames",
    "preprocess",
    "random_sample",
    "scene_box",
    "simulation_pipeline",
    "voxel_downsample",
    "write_frames",
]
