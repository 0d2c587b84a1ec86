"""Gymnasium environments of the square_table and one_leg assembly tasks.

Registered ids: ``qdp/SquareTable-v0`` and ``qdp/OneLeg-v0`` (``gymnasium.make`` after
``import qdp.sim``). Every keyword of :class:`AssemblyEnv` can be passed to ``make``.

Actions (``action_mode="absolute"``, the default): the target tool-centre pose in the world
frame and a gripper command, ``[x, y, z, r6 (6), grip]`` of shape ``(10,)`` with ``r6`` the
6-D rotation (first two columns of the rotation matrix), or with ``rotation="quat"``
``[x, y, z, qw, qx, qy, qz, grip]`` of shape ``(8,)``. ``grip > 0`` closes the gripper,
``grip <= 0`` opens it. ``action_mode="delta"`` takes FurnitureBench's layout
``[dx, dy, dz, qx, qy, qz, qw, grip]`` (note: scalar-*last* quaternion, as FurnitureBench),
applied to the current tool pose.

Position targets outside ``WORKSPACE_LIMITS`` are clipped to it (``info["action_clipped"]``).
Actions of the wrong shape or with NaN/inf entries raise ``ValueError``.

Observations: a dict with ``robot`` (``ee_pos (3,)`` m, ``ee_quat (4,)`` wxyz, ``ee_vel (6,)``
m/s and rad/s, ``gripper_width (1,)`` m, ``joint_pos (7,)`` rad, ``joint_vel (7,)`` rad/s),
``parts (P, 7)`` privileged part poses (pos, wxyz quat), ``contacts (C, 7)`` hole poses,
``assembled (P,)`` int8 flags, ``engaged (C,)`` id of the part engaged in each hole or -1,
``finger_contact (P, 2)`` whether the left/right finger touches each part, the
``stabilize_target (7,)`` pose of the tabletop pushed into the fixture corner,
and, when cameras are requested, ``images[cam]`` with ``rgb``, ``depth`` and ``segmentation``.
Camera calibration is available from :meth:`AssemblyEnv.camera_calibration`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from qdp.assembly import predicates as P
from qdp.assembly.transforms import (
    make_pose, mat_from_rot6d, mat_to_quat, quat_normalize, quat_to_mat, rot_z,
)
from qdp.sim.cameras import CameraFrame, CameraRig
from qdp.sim.core import AssemblySim, SimConfig, SimulationUnstable, resting_pose
from qdp.sim.randomness import level, sample_layout
from qdp.sim.scene import DEFAULT_CAMERAS, WRIST_CAMERA, CalibrationBoard

WORKSPACE_LIMITS = np.array([[0.20, 0.80], [-0.45, 0.45], [0.0, 0.50]])  # m, world x/y/z
CAMERA_NAMES = tuple(c.name for c in DEFAULT_CAMERAS) + (WRIST_CAMERA,)


class AssemblyEnv(gym.Env):
    """One furniture-assembly scene.

    Args:
        furniture: ``"square_table"`` or ``"one_leg"``.
        robot: robot registry name (``"panda"``).
        randomness: ``"low"``, ``"med"`` or ``"high"``.
        action_mode: ``"absolute"`` or ``"delta"``.
        rotation: ``"rot6d"`` or ``"quat"`` (absolute mode only).
        cameras: names of cameras to render into the observation (``front``, ``rear``,
            ``left``, ``right``, ``wrist``); none by default.
        image_size: ``(height, width)`` of rendered images.
        max_episode_steps: truncation limit (FurnitureBench: 3000; learned policies on
            one_leg are usually evaluated with 700).
        shape_variants: ``{part name: variant}`` shape variants, e.g. ``{"leg4": "twisted"}``.
        sim_config: physics settings (timestep, control rate, OSC gains).
        calibration_board: a ChArUco board rendered on the hand, for ``qdp calibrate``
            (:class:`qdp.sim.scene.CalibrationBoard`); None (the default): no board. It overrides
            ``sim_config.calibration_board``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        furniture: str = "square_table",
        robot: str = "panda",
        randomness: str = "med",
        action_mode: str = "absolute",
        rotation: str = "rot6d",
        cameras: tuple[str, ...] = (),
        image_size: tuple[int, int] = (240, 320),
        max_episode_steps: int = 3000,
        shape_variants: dict[str, str] | None = None,
        render_mode: str | None = "rgb_array",
        sim_config: SimConfig | None = None,
        calibration_board: CalibrationBoard | None = None,
    ):
        super().__init__()
        if action_mode not in ("absolute", "delta"):
            raise ValueError(f"unknown action_mode {action_mode!r}; choose 'absolute' or 'delta'")
        if rotation not in ("rot6d", "quat"):
            raise ValueError(f"unknown rotation {rotation!r}; choose 'rot6d' or 'quat'")

        level(randomness)  # validates the name
        for c in cameras:
            if c not in CAMERA_NAMES:
                raise ValueError(f"unknown camera {c!r}; choose from {CAMERA_NAMES}")
        cfg = sim_config or SimConfig()
        cfg = SimConfig(
            furniture=furniture, robot=robot, timestep=cfg.timestep, control_hz=cfg.control_hz,
            osc_every=cfg.osc_every, gains=cfg.gains, shape_variants=dict(shape_variants or {}),
            calibration_board=calibration_board if calibration_board is not None else cfg.calibration_board,
        )
        self.sim = AssemblySim(cfg)
        self.furniture = self.sim.spec  # the FurnitureSpec (gymnasium owns `spec`)
        self.randomness = randomness
        self.action_mode, self.rotation = action_mode, rotation
        self.camera_names = tuple(cameras)
        self.image_size = tuple(image_size)
        self.max_episode_steps = int(max_episode_steps)
        self.render_mode = render_mode
        self.shape_variants = dict(shape_variants or {})
        self._rig: CameraRig | None = None
        self._steps = 0
        self._assembled: dict[int, int] = {}
        self._targets = {self.furniture.part_id(n) for n in self.furniture.targets}
        T = self.sim.stabilize_target
        self._stabilize_target = np.concatenate([T[:3, 3], mat_to_quat(T[:3, :3])])

        nP, nC = self.furniture.n_parts, self.furniture.n_contacts
        adim = 8 if (action_mode == "delta" or rotation == "quat") else 10
        self.action_space = spaces.Box(-np.inf, np.inf, shape=(adim,), dtype=np.float64)
        f = lambda *shape: spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float64)  # noqa: E731
        obs = {
            "robot": spaces.Dict({
                "ee_pos": f(3), "ee_quat": f(4), "ee_vel": f(6), "gripper_width": f(1),
                "joint_pos": f(len(self.sim.arm_qpos)), "joint_vel": f(len(self.sim.arm_qpos)),
            }),
            "parts": f(nP, 7),
            "contacts": f(nC, 7),
            "assembled": spaces.Box(0, 1, shape=(nP,), dtype=np.int8),
            "engaged": spaces.Box(-1, nP - 1, shape=(nC,), dtype=np.int64),
            "finger_contact": spaces.Box(0, 1, shape=(nP, 2), dtype=np.int8),
            "stabilize_target": f(7),
        }
        if cameras:
            H, W = self.image_size
            obs["images"] = spaces.Dict({
                c: spaces.Dict({
                    "rgb": spaces.Box(0, 255, (H, W, 3), np.uint8),
                    "depth": spaces.Box(0, np.inf, (H, W), np.float32),
                    "segmentation": spaces.Box(0, nP + 1, (H, W), np.int32),
                })
                for c in cameras
            })
        self.observation_space = spaces.Dict(obs)

    # ---------------------------------------------------------------- cameras
    @property
    def rig(self) -> CameraRig:
        if self._rig is None:
            m = self.sim.model
            labels = np.zeros(m.ngeom, dtype=np.int32)
            for i, b in enumerate(self.sim.part_bodies):
                labels[m.geom_bodyid == b] = i + 1
            robot_root = m.body(self.sim.robot.root_body).id
            labels[m.body_rootid[m.geom_bodyid] == robot_root] = self.furniture.n_parts + 1
            self._rig = CameraRig(m, labels, *self.image_size)
        return self._rig

    def render_camera(self, name: str, **kw) -> CameraFrame:
        """Render one camera now (any camera of the scene, not only those in the observation)."""
        return self.rig.render(self.sim.data, name, **kw)

    def camera_calibration(self, name: str) -> dict[str, np.ndarray]:
        """``{"intrinsics": (3, 3), "cam_to_world": (4, 4)}`` (OpenCV convention)."""
        return {
            "intrinsics": self.rig.intrinsics(name),
            "cam_to_world": self.rig.cam_to_world(self.sim.data, name),
        }

    def render(self) -> np.ndarray:
        return self.render_camera("front", depth=False, segmentation=False).rgb

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset to a random layout at the env's randomness.

        Options:
            ``layout``: ``(P, 3)`` (x, y, yaw) to use instead of sampling.
            ``assembled``: ``{leg name: hole name}`` legs to start seated in those holes.
            ``tabletop_in_corner``: start with the tabletop already stabilized.
        """
        super().reset(seed=seed)
        options = dict(options or {})
        spec = self.furniture
        assembled = {
            spec.part_id(p): spec.contact_id(c) for p, c in dict(options.pop("assembled", {})).items()
        }
        corner = bool(options.pop("tabletop_in_corner", False))
        layout = options.pop("layout", None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; known: layout, assembled, tabletop_in_corner")
        base = spec.part_id(spec.base)
        skip = tuple(assembled) + ((base,) if corner else ())
        if layout is None:
            layout = sample_layout(spec, self.randomness, self.np_random, skip=skip)
        layout = np.asarray(layout, dtype=np.float64)
        if layout.shape != (spec.n_parts, 3):
            raise ValueError(f"layout must have shape ({spec.n_parts}, 3) of (x, y, yaw), got {layout.shape}")
        poses = np.array([resting_pose(spec, i, *layout[i]) for i in range(spec.n_parts)])
        if corner:
            poses[base] = self.sim.stabilize_target
        self.sim.reset(poses, assembled=assembled)
        self._steps = 0
        self._assembled = self.sim.assembled_pairs()
        return self._obs(), self._info(unstable=False, clipped=False, new=[])

    # ------------------------------------------------------------------- step
    def _parse_action(self, action) -> tuple[np.ndarray, np.ndarray, bool, bool]:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(
                f"action has shape {a.shape}, expected {self.action_space.shape} "
                f"(action_mode={self.action_mode!r}, rotation={self.rotation!r}; see qdp.sim.env)"
            )
        if not np.isfinite(a.sum()):
            raise ValueError(f"action contains NaN or infinite values: {a}")
        grip = bool(a[-1] > 0)
        if self.action_mode == "delta":
            T = self.sim.ee_pose()
            pos = T[:3, 3] + a[:3]
            dq = quat_normalize(np.array([a[6], a[3], a[4], a[5]]))  # xyzw -> wxyz
            R = quat_to_mat(dq) @ T[:3, :3]
        elif self.rotation == "quat":
            pos, R = a[:3], quat_to_mat(a[3:7])
        else:
            pos, R = a[:3], _rot6d_to_mat(a[3:9])
        lo, hi = WORKSPACE_LIMITS[:, 0], WORKSPACE_LIMITS[:, 1]
        clipped = bool((pos < lo).any() or (pos > hi).any())
        return (np.clip(pos, lo, hi) if clipped else pos.copy()), R, grip, clipped

    def step(self, action):
        pos, R, grip, clipped = self._parse_action(action)
        self.sim.set_target(pos, R, grip)
        unstable, new = False, []
        try:
            new = self.sim.control_step()
        except SimulationUnstable:
            unstable = True
        self._steps += 1
        before = set(self._assembled)
        self._assembled = self.sim.assembled_pairs() if not unstable else {}
        reward = float(len((set(self._assembled) - before) & self._targets))
        success = (not unstable) and self._targets <= set(self._assembled)
        terminated = success or unstable
        truncated = (not terminated) and self._steps >= self.max_episode_steps
        return self._obs(), reward, terminated, truncated, self._info(unstable, clipped, new, success)

    # --------------------------------------------------------------- reading
    def _obs(self) -> dict:
        sim = self.sim
        d = sim.data
        sites = sim.hole_sites
        contact_quats = np.empty((len(sites), 4))
        for k, sid in enumerate(sites):
            mujoco.mju_mat2Quat(contact_quats[k], d.site_xmat[sid])
        ee_quat = np.empty(4)
        mujoco.mju_mat2Quat(ee_quat, d.site_xmat[sim.tcp_site])
        assembled = np.zeros(self.furniture.n_parts, dtype=np.int8)
        for i in self._assembled:
            assembled[i] = 1
        obs = {
            "robot": {
                "ee_pos": d.site_xpos[sim.tcp_site].copy(),
                "ee_quat": ee_quat,
                "ee_vel": sim.ee_velocity(),
                "gripper_width": np.array([sim.gripper_width()]),
                "joint_pos": d.qpos[sim.arm_qpos].copy(),
                "joint_vel": d.qvel[sim.arm_dofs].copy(),
            },
            "parts": np.concatenate([d.xpos[sim.part_bodies], d.xquat[sim.part_bodies]], axis=1),
            "contacts": np.concatenate([d.site_xpos[sites], contact_quats], axis=1),
            "assembled": assembled,
            "engaged": sim.threads.engaged.copy(),
            "finger_contact": sim.finger_contacts().astype(np.int8),
            "stabilize_target": self._stabilize_target,
        }
        if self.camera_names:
            obs["images"] = {}
            for c in self.camera_names:
                fr = self.render_camera(c)
                obs["images"][c] = {"rgb": fr.rgb, "depth": fr.depth, "segmentation": fr.segmentation}
        return obs

    def _info(self, unstable: bool, clipped: bool, new: list, success: bool = False) -> dict:
        names = self.furniture
        return {
            "success": bool(success),
            "assembled": {names.parts[i].name: names.contacts[j].name for i, j in self._assembled.items()},
            "new_engagements": [(names.parts[i].name, names.contacts[j].name) for i, j in new],
            "sim_unstable": bool(unstable),
            "action_clipped": bool(clipped),
            "steps": self._steps,
        }

    def scene_state(self) -> P.SceneState:
        """The predicates' view of the current state (privileged)."""
        return self.sim.scene_state()

    # ------------------------------------------------------- state, perturbation
    def get_state(self) -> np.ndarray:
        """Full simulator state vector (see :meth:`AssemblySim.get_state`)."""
        return self.sim.get_state()

    def set_state(self, state: np.ndarray) -> None:
        """Restore a state from :meth:`get_state`; episode bookkeeping follows the state."""
        self.sim.set_state(state)
        self._assembled = self.sim.assembled_pairs()

    def push_part(self, part: str, linear_velocity=(0.0, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0)) -> None:
        """Perturbation: add a velocity kick (world frame, m/s and rad/s) to a part, e.g. to
        push the tabletop mid-episode. Engaged legs follow through their threads."""
        i = self.furniture.part_id(part)
        a = self.sim.part_dofs[i]
        d = self.sim.data
        d.qvel[a:a + 3] += np.asarray(linear_velocity, dtype=np.float64)
        R = d.xmat[self.sim.part_bodies[i]].reshape(3, 3)
        d.qvel[a + 3:a + 6] += R.T @ np.asarray(angular_velocity, dtype=np.float64)  # body frame

    def jitter_parts(self, rng: np.random.Generator, pos: float, yaw: float) -> None:
        """Per-step jitter of asset states (the paper's data augmentation): every part that is
        neither touched by a finger nor screwed into the tabletop is moved by a uniform
        ``+-pos`` (m) in x and y and turned by ``+-yaw`` (rad) about the vertical; legs engaged
        in the tabletop move with it."""
        sim = self.sim
        touched = sim.finger_contacts().any(axis=1)
        engaged = set(int(i) for i in sim.threads.engaged if i >= 0)
        poses = sim.part_poses()
        base = self.furniture.part_id(self.furniture.base)
        for i in range(self.furniture.n_parts):
            if touched[i] or i in engaged:
                continue
            if i == base and any(touched[j] for j in engaged):
                continue  # a leg held in the fingers is screwed into it
            d = rng.uniform(-1.0, 1.0, 3) * np.array([pos, pos, yaw])
            T = poses[i]
            T_new = make_pose(T[:3, 3] + [d[0], d[1], 0.0], rot_z(d[2]) @ T[:3, :3])
            sim.move_part(i, T_new)

    def close(self):
        if self._rig is not None:
            self._rig.close()
            self._rig = None


def _rot6d_to_mat(r6: np.ndarray) -> np.ndarray:
    """Single-vector fast path of :func:`qdp.assembly.transforms.mat_from_rot6d`."""
    ax, ay, az, bx, by, bz = (float(v) for v in r6)
    na = (ax * ax + ay * ay + az * az) ** 0.5
    if na < 1e-6:
        return mat_from_rot6d(r6)  # raises with the explanation
    ax, ay, az = ax / na, ay / na, az / na
    d = ax * bx + ay * by + az * bz
    bx, by, bz = bx - d * ax, by - d * ay, bz - d * az
    nb = (bx * bx + by * by + bz * bz) ** 0.5
    if nb < 1e-6:
        return mat_from_rot6d(r6)
    bx, by, bz = bx / nb, by / nb, bz / nb
    return np.array([
        [ax, bx, ay * bz - az * by],
        [ay, by, az * bx - ax * bz],
        [az, bz, ax * by - ay * bx],
    ])
