"""``qdp calibrate``: each static camera's pose in the robot base frame from a ChArUco board
carried by the gripper (eye-to-hand calibration).

The board is fixed on the tool; the cameras are fixed in the base. At each of ``N >= 10`` tool
poses the arm reports its tool pose ``A_i = T_base_tool_i`` (its own kinematics, as on a real
rig) and each camera that sees the board measures ``B_i = T_cam_board_i`` (ChArUco corners +
``solvePnP``). For every camera ``X = T_base_cam`` and the one board mount ``Z = T_tool_board``::

    A_i Z = X B_i

:func:`solve` starts each camera from OpenCV's hand-eye solver (``cv2.calibrateHandEye`` on the
inverted tool poses, the eye-to-hand form) and then refines all cameras and the shared mount
together by minimising the corners' reprojection error over every view (Levenberg-Marquardt,
numpy, a Huber loss of 1 px). The camera intrinsics are the device's (the frames'
``intrinsics``); only extrinsics are estimated.

Frames and units: poses are ``(4, 4)`` rigid transforms, m; ``T_a_b`` maps points of frame ``b``
into frame ``a``. Camera frames are OpenCV's (x right, y down, z forward); the board frame is
OpenCV's ChArUco frame (origin at the pattern's top-left outer corner, x along the columns, y
along the rows, z into the board).

The frames a rig delivers carry a ``cam_to_world``; for an uncalibrated rig that is a placeholder
(identity) and :func:`calibrate` never reads it.

OpenCV (``opencv-python-headless==5.1.0.95``) is an optional extra, imported inside the
functions that need it (``pip install 'qdp[calib]'``).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import imageio.v2 as imageio
import numpy as np

from qdp.assembly.transforms import make_pose, mat_to_quat, pose_inv, quat_to_mat
from qdp.common.cache import cache_dir
from qdp.robot.base import Arm, Rig, ToolCommand
from qdp.robot.calibration_file import CalibrationError, CameraCalibration, RigCalibration
from qdp.sim.scene import CalibrationBoard

CV2_HINT = ("qdp calibrate needs OpenCV's ChArUco detector and hand-eye solver: "
            "pip install 'qdp[calib]' (opencv-python-headless==5.1.0.95)")


def _cv2():
    """The ``cv2`` module, or a :class:`RuntimeError` saying how to install it."""
    try:
        import cv2
    except ImportError as e:
        raise RuntimeError(f"{CV2_HINT} ({e})") from None
    if not hasattr(cv2, "aruco") or not hasattr(cv2.aruco, "CharucoDetector"):
        raise RuntimeError(f"{CV2_HINT}: this OpenCV ({getattr(cv2, '__version__', '?')}) has no "
                           "cv2.aruco.CharucoDetector")
    return cv2


# --------------------------------------------------------------------------- the board
@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board.

    Attributes:
        squares_x: chessboard squares along the board's x (columns).
        squares_y: squares along y (rows).
        square_length: side of a chessboard square, m (as printed: measure it on a real board).
        marker_length: side of an ArUco marker inside a white square, m.
        dictionary: an OpenCV predefined ArUco dictionary name (``cv2.aruco.DICT_*``).
        margin: white border around the pattern on the printed face, m.
    """

    squares_x: int = 5
    squares_y: int = 4
    square_length: float = 0.036
    marker_length: float = 0.027
    dictionary: str = "DICT_4X4_50"
    margin: float = 0.008

    def __post_init__(self):
        if self.squares_x < 3 or self.squares_y < 3:
            raise ValueError(f"a ChArUco board needs at least 3x3 squares, got {self.squares_x}x{self.squares_y}")
        if not 0 < self.marker_length < self.square_length:
            raise ValueError(f"marker length {self.marker_length} m must be positive and below the square length "
                             f"{self.square_length} m")
        if self.margin < 0:
            raise ValueError(f"board margin must be >= 0, got {self.margin}")

    @property
    def pattern_size(self) -> tuple[float, float]:
        """``(width, height)`` of the chessboard pattern, m."""
        return self.squares_x * self.square_length, self.squares_y * self.square_length

    @property
    def face_size(self) -> tuple[float, float]:
        """``(width, height)`` of the printed face (pattern and margins), m."""
        w, h = self.pattern_size
        return w + 2 * self.margin, h + 2 * self.margin

    @property
    def n_corners(self) -> int:
        """Inner chessboard corners (the ChArUco corners)."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    def corners(self) -> np.ndarray:
        """``(n_corners, 3)`` the ChArUco corners in the board frame (OpenCV's id order), m."""
        return np.asarray(charuco_board(self).getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    @classmethod
    def parse(cls, text: str) -> "BoardSpec":
        """``"5x4,0.036,0.027,DICT_4X4_50"`` (squares x by y, square and marker length in m, the
        dictionary; the last three optional)."""
        parts = [p.strip() for p in text.split(",") if p.strip()]
        try:
            sx, sy = (int(v) for v in parts[0].lower().split("x"))
            kw = {"squares_x": sx, "squares_y": sy}
            if len(parts) > 1:
                kw["square_length"] = float(parts[1])
            if len(parts) > 2:
                kw["marker_length"] = float(parts[2])
            if len(parts) > 3:
                kw["dictionary"] = parts[3]
        except (ValueError, IndexError):
            raise ValueError(f"board {text!r}: expected 'SXxSY[,square_m[,marker_m[,DICT_NAME]]]', e.g. "
                             "'5x4,0.036,0.027,DICT_4X4_50'") from None
        return cls(**kw)


def charuco_board(spec: BoardSpec):
    """The ``cv2.aruco.CharucoBoard`` of ``spec``."""
    cv2 = _cv2()
    name = spec.dictionary.upper()
    if not name.startswith("DICT_"):
        name = "DICT_" + name
    if not hasattr(cv2.aruco, name):
        known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise ValueError(f"unknown ArUco dictionary {spec.dictionary!r}; choose one of {known}")
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    n_markers = (spec.squares_x * spec.squares_y) // 2
    if n_markers > d.bytesList.shape[0]:
        raise ValueError(f"a {spec.squares_x}x{spec.squares_y} board needs {n_markers} markers; {name} has "
                         f"{d.bytesList.shape[0]}")
    return cv2.aruco.CharucoBoard((spec.squares_x, spec.squares_y), spec.square_length, spec.marker_length, d)


def board_image(spec: BoardSpec, px_per_m: float = 4000.0) -> np.ndarray:
    """``(H, W)`` uint8 image of the printed face (pattern and white margins) at ``px_per_m``
    pixels per metre, each square a whole number of pixels; row 0 is the board's top (y = 0)."""
    sq = int(round(spec.square_length * px_per_m))
    m = int(round(spec.margin * px_per_m))
    if sq < 20:
        raise ValueError(f"{px_per_m} px/m gives {sq} px per square; use at least {20 / spec.square_length:.0f}")
    W, H = spec.squares_x * sq + 2 * m, spec.squares_y * sq + 2 * m
    return np.asarray(charuco_board(spec).generateImage((W, H), marginSize=m, borderBits=1), dtype=np.uint8)


# --------------------------------------------------------------------------- detection
@dataclass(frozen=True)
class BoardDetection:
    """The board seen by one camera in one image.

    Attributes:
        T_cam_board: ``(4, 4)`` board frame -> camera frame (PnP), m.
        ids: ``(N,)`` ChArUco corner ids; ``image_points``: ``(N, 2)`` px; ``object_points``:
            ``(N, 3)`` board frame, m.
        reprojection_px: RMS reprojection error of the PnP pose, px.
    """

    T_cam_board: np.ndarray
    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    reprojection_px: float

    @property
    def n_corners(self) -> int:
        return int(len(self.ids))


def detect_board(rgb: np.ndarray, K: np.ndarray, spec: BoardSpec, dist: np.ndarray | None = None,
                 min_corners: int = 6) -> BoardDetection | None:
    """Find the ChArUco board in a colour image and its pose.

    Args:
        rgb: ``(H, W, 3)`` uint8 (RGB) or ``(H, W)`` grey image.
        K: ``(3, 3)`` pinhole intrinsics, px.
        spec: the board.
        dist: OpenCV distortion coefficients, or None (none).
        min_corners: fewer detected corners (or corners all on one line) give None.

    Returns:
        A :class:`BoardDetection`, or None when the board is not (well enough) seen.
    """
    cv2 = _cv2()
    img = np.asarray(rgb)
    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
    board = charuco_board(spec)
    cc, ci, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(img)
    if ci is None or len(ci) < max(4, min_corners):
        return None
    if board.checkCharucoCornersCollinear(ci):
        return None
    obj, imgp = board.matchImagePoints(cc, ci)
    obj = np.asarray(obj, dtype=np.float64).reshape(-1, 3)
    imgp = np.asarray(imgp, dtype=np.float64).reshape(-1, 2)
    K = np.asarray(K, dtype=np.float64)
    D = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64)
    ok, rv, tv = cv2.solvePnP(obj, imgp, K, D, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rv, tv = cv2.solvePnPRefineLM(obj, imgp, K, D, rv, tv)
    if float(tv.ravel()[2]) <= 0:
        return None
    proj, _ = cv2.projectPoints(obj, rv, tv, K, D)
    err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - imgp) ** 2, axis=1))))
    T = make_pose(np.asarray(tv, dtype=np.float64).ravel(), cv2.Rodrigues(rv)[0])
    return BoardDetection(T, np.asarray(ci).ravel().astype(np.int64), imgp, obj, err)


# --------------------------------------------------------------------------- rotations
def _exp(w: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation of the rotation vector ``w (3,)`` rad (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    th = float(np.linalg.norm(w))
    Kx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-9:
        return np.eye(3) + Kx
    return np.eye(3) + np.sin(th) / th * Kx + (1 - np.cos(th)) / th ** 2 * Kx @ Kx


def _log(R: np.ndarray) -> np.ndarray:
    """Rotation vector ``(3,)`` rad of ``R (3, 3)``."""
    q = mat_to_quat(np.asarray(R, dtype=np.float64))
    q = q if q[0] >= 0 else -q
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return 2.0 * q[1:]
    return 2.0 * np.arctan2(s, q[0]) * q[1:] / s


def pose_error(T_est: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """``(translation mm, rotation deg)`` between two ``(4, 4)`` poses."""
    D = pose_inv(np.asarray(T_ref, dtype=np.float64)) @ np.asarray(T_est, dtype=np.float64)
    return float(1000.0 * np.linalg.norm(T_est[:3, 3] - T_ref[:3, 3])), float(np.rad2deg(np.linalg.norm(_log(D[:3, :3]))))


# --------------------------------------------------------------------------- poses
def calibration_poses(n: int = 12, *, centre=(0.50, 0.0, 0.14), seed: int = 0,
                      base_rot: np.ndarray | None = None, board: BoardSpec | None = None,
                      board_in_tool: np.ndarray | None = None,
                      tilt_deg: tuple[float, float] = (18.0, 35.0), spread: float = 0.05,
                      max_yaw_deg: float = 110.0) -> np.ndarray:
    """Diverse tool poses that show the board to cameras all around the workspace.

    Pose ``i`` tilts the board's face (its outward normal, ``-z`` of the board frame) by
    ``tilt_deg`` from up toward an azimuth ``phi_i`` spread evenly around the circle (seeded
    jitter), turns the tool about the vertical by ``phi_i`` (clipped to
    ``max_yaw_deg``) so the board sticks out toward the side it faces, and puts the board's
    centre within ``spread`` of ``centre``. The poses come in azimuth order, so the wrist turns a
    little between them and never round past its range (:func:`solve` orders the views for the
    hand-eye solve itself).

    Args:
        n: number of poses (>= 10 for a good calibration; >= 3 needed).
        centre: ``(3,)`` m, base frame: where the board's centre should hover (in every camera's
            view, above the parts).
        seed: seeds the jitter.
        base_rot: ``(3, 3)`` the untilted tool orientation, with the board face up (default the
            Panda's tool pointing down, fingers along the base y axis).
        board: the board (its size places its centre); default :class:`BoardSpec`'s.
        board_in_tool: ``(4, 4)`` nominal board frame in the tool frame (a drawing's value is
            enough; it is estimated by the calibration). Default: the simulator's mount.
        tilt_deg: ``(min, max)`` tilt of the face from up, degrees.
        spread: m, jitter of the board centre about ``centre``.
        max_yaw_deg: largest turn of the tool about the vertical (the wrist's range), degrees.

    Returns:
        ``(n, 4, 4)`` tool poses in the base frame.
    """
    if n < 3:
        raise ValueError(f"hand-eye calibration needs at least 3 poses (10 or more recommended), got {n}")
    rng = np.random.default_rng(seed)
    R0 = np.diag([1.0, -1.0, -1.0]) if base_rot is None else np.asarray(base_rot, dtype=np.float64)
    spec = board or BoardSpec()
    Z = sim_board_in_tool(spec) if board_in_tool is None else np.asarray(board_in_tool, dtype=np.float64)
    c_face = Z[:3, :3] @ (np.array([*spec.pattern_size, 0.0]) / 2) + Z[:3, 3]  # the pattern's centre, tool frame
    phi0 = rng.uniform(-np.pi, np.pi)
    phis = np.sort(np.angle(np.exp(1j * (phi0 + 2 * np.pi * np.arange(n) / n + rng.uniform(-0.3, 0.3, n)))))
    out = []
    for phi in phis:  # in azimuth order: the wrist turns a little between poses, never round
        tilt = np.deg2rad(rng.uniform(*tilt_deg))
        yaw = float(np.clip(phi, -np.deg2rad(max_yaw_deg), np.deg2rad(max_yaw_deg))) + rng.uniform(-0.15, 0.15)
        toward = np.array([np.cos(phi), np.sin(phi), 0.0])
        axis = np.cross([0.0, 0.0, 1.0], toward)  # tilting about it turns up toward `toward`
        R = _exp(axis * tilt) @ _exp(np.array([0.0, 0.0, yaw])) @ R0
        c = np.asarray(centre, dtype=np.float64) + rng.uniform(-spread, spread, 3) * np.array([1.0, 1.0, 0.5])
        out.append(make_pose(c - R @ c_face, R))
    return np.array(out)


# --------------------------------------------------------------------------- collection
@dataclass
class View:
    """One arm pose: the reported tool pose and what each camera saw.

    Attributes:
        T_base_tool: ``(4, 4)`` the arm's reported tool pose after settling.
        detections: ``{camera: BoardDetection}`` of the cameras that saw the board.
        intrinsics: ``{camera: (3, 3)}`` of every camera's frame.
        reached: whether the tool reached the commanded pose (within 1 cm, 2 deg).
    """

    T_base_tool: np.ndarray
    detections: dict
    intrinsics: dict
    reached: bool = True


def _slerp_mat(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    return R0 @ _exp(s * _log(R0.T @ R1))


def move_to(arm: Arm, T_target: np.ndarray, *, grip: float = 1.0, speed: float = 0.08,
            ang_speed: float = 0.5, settle_ticks: int = 6, max_settle_ticks: int = 40,
            still_mps: float = 2e-3, still_radps: float = 1e-2) -> bool:
    """Stream interpolated :class:`ToolCommand`s from the current tool pose to ``T_target``
    ``(4, 4)`` (at most ``speed`` m/s and ``ang_speed`` rad/s), then hold it until the tool is
    still (``tool_vel`` under ``still_mps`` / ``still_radps``, after at least ``settle_ticks``).
    Returns whether it got within 1 cm and 2 degrees of the target."""
    s0 = arm.state()
    p0, R0 = np.asarray(s0.tool_pos, dtype=np.float64), quat_to_mat(np.asarray(s0.tool_quat, dtype=np.float64))
    p1, R1 = T_target[:3, 3], T_target[:3, :3]
    dist, ang = float(np.linalg.norm(p1 - p0)), float(np.linalg.norm(_log(R0.T @ R1)))
    steps = max(1, int(np.ceil(max(dist / speed, ang / ang_speed) / arm.period_s)))
    for k in range(1, steps + 1):
        s = k / steps
        arm.command(ToolCommand(p0 + s * (p1 - p0), _slerp_mat(R0, R1, s), grip))
        arm.wait()
    hold = ToolCommand(p1.copy(), R1.copy(), grip)
    for k in range(max_settle_ticks):
        arm.command(hold)
        arm.wait()
        v = np.asarray(arm.state().tool_vel, dtype=np.float64)
        if k + 1 >= settle_ticks and np.linalg.norm(v[:3]) < still_mps and np.linalg.norm(v[3:]) < still_radps:
            break
    st = arm.state()
    T = make_pose(st.tool_pos, quat_to_mat(st.tool_quat))
    e_mm, e_deg = pose_error(T, T_target)
    return e_mm < 10.0 and e_deg < 2.0


def collect_views(arm: Arm, rig: Rig, board: BoardSpec, poses: np.ndarray, *, grip: float = 1.0,
                  min_corners: int = 6, progress: Callable[[str], None] | None = None) -> list[View]:
    """Move through ``poses`` ``(N, 4, 4)``; at each, read the arm's tool pose and the rig's
    frames (which must carry RGB) and detect the board in each. ``grip > 0`` keeps the gripper
    closed on a held board. Frames' ``cam_to_world`` is never read."""
    views = []
    for i, T in enumerate(np.asarray(poses, dtype=np.float64)):
        reached = move_to(arm, T, grip=grip)
        st = arm.state()
        T_tool = make_pose(np.asarray(st.tool_pos, dtype=np.float64), quat_to_mat(np.asarray(st.tool_quat, dtype=np.float64)))
        fs = rig.read()
        dets, Ks = {}, {}
        for fr in fs.frames:
            if fr.rgb is None:
                raise CalibrationError(f"camera {fr.name!r} delivered no colour image; the board is detected in "
                                       "colour: make the rig with RGB (SimRig(..., rgb=True))")
            Ks[fr.name] = np.asarray(fr.intrinsics, dtype=np.float64)
            d = detect_board(fr.rgb, fr.intrinsics, board, min_corners=min_corners)
            if d is not None:
                dets[fr.name] = d
        views.append(View(T_tool, dets, Ks, reached))
        if progress is not None:
            seen = ", ".join(f"{k} {v.n_corners}" for k, v in dets.items()) or "nothing"
            progress(f"pose {i + 1}/{len(poses)}{'' if reached else ' (not reached)'}: corners {seen}")
    return views


# --------------------------------------------------------------------------- solve
def _hand_eye_init(A: list[np.ndarray], B: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``(X = T_base_cam, Z = T_tool_board)`` from OpenCV's hand-eye solver in eye-to-hand form."""
    cv2 = _cv2()
    order = [0]  # greedily the view most turned from the last: well-conditioned motions
    while len(order) < len(A):
        rest = [i for i in range(len(A)) if i not in order]
        order.append(max(rest, key=lambda i: np.linalg.norm(_log(A[order[-1]][:3, :3].T @ A[i][:3, :3]))))
    A, B = [A[i] for i in order], [B[i] for i in order]
    Ainv = [pose_inv(a) for a in A]  # base -> tool, passed where OpenCV wants gripper -> base
    R, t = cv2.calibrateHandEye([a[:3, :3] for a in Ainv], [a[:3, 3] for a in Ainv],
                                [b[:3, :3] for b in B], [b[:3, 3] for b in B], method=cv2.CALIB_HAND_EYE_PARK)
    X = make_pose(np.asarray(t, dtype=np.float64).ravel(), np.asarray(R, dtype=np.float64))
    Zs = [pose_inv(a) @ X @ b for a, b in zip(A, B)]
    return X, _mean_pose(Zs)


def _mean_pose(Ts: Sequence[np.ndarray]) -> np.ndarray:
    """The chordal mean of rigid transforms ``(4, 4)``."""
    M = np.sum([T[:3, :3] for T in Ts], axis=0)
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return make_pose(np.mean([T[:3, 3] for T in Ts], axis=0), R)


def _vec(T: np.ndarray) -> np.ndarray:
    return np.concatenate([_log(T[:3, :3]), T[:3, 3]])


def _mat(v: np.ndarray) -> np.ndarray:
    return make_pose(v[3:], _exp(v[:3]))


def _project(K: np.ndarray, T_cam_board: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``(N, 2)`` px of board points ``P (N, 3)``."""
    Pc = P @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
    uv = Pc[:, :2] / Pc[:, 2:3]
    return uv * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]]) + np.outer(uv[:, 1], [K[0, 1], 0.0])


def _refine(obs: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]], X0: list[np.ndarray],
            Z0: np.ndarray, huber_px: float = 1.0, iters: int = 30) -> tuple[list[np.ndarray], np.ndarray]:
    """Levenberg-Marquardt over ``Z`` and every ``X_c`` minimising the corners' reprojection
    error; ``obs``: ``(camera index, A_i (4, 4), K (3, 3), object points (N, 3), image points (N, 2))``."""
    nc = len(X0)
    x = np.concatenate([_vec(Z0)] + [_vec(X) for X in X0])

    def resid(x):
        Z = _mat(x[:6])
        Xinv = [pose_inv(_mat(x[6 + 6 * c: 12 + 6 * c])) for c in range(nc)]
        return np.concatenate([(_project(K, Xinv[c] @ A @ Z, P) - uv).ravel() for c, A, K, P, uv in obs])

    def weights(r):
        a = np.abs(r)
        return np.where(a <= huber_px, 1.0, huber_px / np.maximum(a, 1e-12))

    lam = 1e-3
    r = resid(x)
    w = weights(r)
    cost = float(np.sum(w * r * r))
    for _ in range(iters):
        J = np.empty((r.size, x.size))
        for k in range(x.size):
            h = 1e-7 if k % 6 < 3 else 1e-7
            dx = np.zeros_like(x)
            dx[k] = h
            J[:, k] = (resid(x + dx) - r) / h
        JtW = J.T * w
        H, g = JtW @ J, JtW @ r
        improved = False
        for _ in range(10):
            step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), -g)
            r_new = resid(x + step)
            w_new = weights(r_new)
            c_new = float(np.sum(w_new * r_new * r_new))
            if c_new < cost:
                x, r, w, cost, lam = x + step, r_new, w_new, c_new, max(lam / 10, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved or np.linalg.norm(step) < 1e-10:
            break
    return [_mat(x[6 + 6 * c: 12 + 6 * c]) for c in range(nc)], _mat(x[:6])


def solve(views: list[View], cameras: Sequence[str], *, min_views: int = 4, refine: bool = True
          ) -> tuple[dict[str, np.ndarray], np.ndarray, dict]:
    """Camera poses from the collected views.

    Args:
        views: from :func:`collect_views`.
        cameras: the cameras to calibrate.
        min_views: a camera that saw the board in fewer views raises :class:`CalibrationError`.
        refine: the joint reprojection refinement (else hand-eye only, per camera).

    Returns:
        ``({camera: T_base_cam (4, 4)}, T_tool_board (4, 4), {camera: residuals})``; residuals:
        ``views``, ``reprojection_px_median`` / ``_max`` (per-view RMS under the solution),
        ``pnp_reprojection_px_median``, ``pose_residual_mm_median`` / ``_max`` and
        ``pose_residual_deg_median`` / ``_max`` (of ``X B_i (A_i Z)^-1``, ideally identity).
    """
    counts = {c: sum(1 for v in views if c in v.detections) for c in cameras}
    short = {c: n for c, n in counts.items() if n < max(3, min_views)}
    if short:
        raise CalibrationError(
            f"too few views of the board: {short} (views with the board seen, of {len(views)} poses; each camera "
            f"needs {max(3, min_views)}). Check that the board spec (squares, lengths, dictionary) matches the "
            "printed board, that the board is lit and in each camera's view at the poses, or give more --poses")
    X, Zs = {}, []
    for c in cameras:
        A = [v.T_base_tool for v in views if c in v.detections]
        B = [v.detections[c].T_cam_board for v in views if c in v.detections]
        X[c], Zc = _hand_eye_init(A, B)
        Zs.append(Zc)
    Z = _mean_pose(Zs)
    if refine:
        obs = [(ci, v.T_base_tool, v.intrinsics[c], v.detections[c].object_points, v.detections[c].image_points)
               for ci, c in enumerate(cameras) for v in views if c in v.detections]
        Xl, Z = _refine(obs, [X[c] for c in cameras], Z)
        X = dict(zip(cameras, Xl))
    res = {}
    for c in cameras:
        rep, pmm, pdeg, pnp = [], [], [], []
        for v in views:
            d = v.detections.get(c)
            if d is None:
                continue
            uv = _project(v.intrinsics[c], pose_inv(X[c]) @ v.T_base_tool @ Z, d.object_points)
            rep.append(float(np.sqrt(np.mean(np.sum((uv - d.image_points) ** 2, axis=1)))))
            pnp.append(d.reprojection_px)
            e_mm, e_deg = pose_error(X[c] @ d.T_cam_board, v.T_base_tool @ Z)
            pmm.append(e_mm)
            pdeg.append(e_deg)
        res[c] = {"views": len(rep), "reprojection_px_median": float(np.median(rep)), "reprojection_px_max": float(np.max(rep)),
                  "pnp_reprojection_px_median": float(np.median(pnp)),
                  "pose_residual_mm_median": float(np.median(pmm)), "pose_residual_mm_max": float(np.max(pmm)),
                  "pose_residual_deg_median": float(np.median(pdeg)), "pose_residual_deg_max": float(np.max(pdeg))}
    return X, Z, res


def calibrate(arm: Arm, rig: Rig, board: BoardSpec, poses: np.ndarray, *, cameras: Sequence[str] | None = None,
              min_views: int = 4, grip: float = 1.0, refine: bool = True,
              progress: Callable[[str], None] | None = None) -> tuple[RigCalibration, dict]:
    """Eye-to-hand calibration of the rig's cameras (module docstring).

    Args:
        arm: drives the board through ``poses``; its reported tool poses are the reference.
        rig: the cameras, delivering RGB; their frames' ``cam_to_world`` is not read.
        board: the board on the tool.
        poses: ``(N, 4, 4)`` tool poses in the base frame (:func:`calibration_poses`).
        cameras: which of the rig's cameras to calibrate (default all).
        min_views: views of the board each camera needs.
        grip: the gripper command while moving (``> 0`` closed, holding the board).
        refine: the joint reprojection refinement after the hand-eye solve.
        progress: called with a line per pose.

    Returns:
        ``(RigCalibration, report)``: the calibration (``cam_to_world`` per camera, intrinsics
        left to the device, the residuals per camera) and a report dict (``cameras`` residuals,
        ``board``, ``board_in_tool (4x4)``, ``poses``, ``poses_reached``, ``wall_s``).
    """
    t0 = time.monotonic()
    _cv2()
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4) tool poses, got shape {poses.shape}")
    cams = tuple(rig.cameras if cameras is None else cameras)
    missing = [c for c in cams if c not in rig.cameras]
    if missing:
        raise ValueError(f"cameras {missing} are not in the rig (it has {list(rig.cameras)})")
    views = collect_views(arm, rig, board, poses, grip=grip, progress=progress)
    X, Z, res = solve(views, cams, min_views=min_views, refine=refine)
    calib = RigCalibration(
        tuple(CameraCalibration(c, X[c], None, residuals=dict(res[c])) for c in cams),
        method=f"charuco eye-to-hand, {len(poses)} poses, {'hand-eye + reprojection refinement' if refine else 'hand-eye'}",
        extra={"board": asdict(board), "board_in_tool": Z.tolist(),
               "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")},
    )
    report = {"cameras": res, "board": asdict(board), "board_in_tool": Z.tolist(), "poses": int(len(poses)),
              "poses_reached": int(sum(v.reached for v in views)),
              "views_per_camera": {c: res[c]["views"] for c in cams}, "wall_s": round(time.monotonic() - t0, 2)}
    return calib, report


# --------------------------------------------------------------------------- the simulator's board
SIM_BOARD_GAP = 0.04
"""m between the tool axis and the board's near edge, along the tool's x (clear of the hand)."""
SIM_BOARD_DROP = 0.02
"""m of the board's face along the tool's z: 2 cm past the tool centre (below the fingertips when the
tool points down), so the fingers hide none of it from the cameras above."""


def sim_board_in_tool(spec: BoardSpec) -> np.ndarray:
    """``(4, 4)`` the board frame (OpenCV's ChArUco frame) in the tool frame, exactly, for the
    simulator's mount (:func:`sim_board`): face up when the tool points down, beside the hand
    along the tool's +x, its columns along the tool's x."""
    w, h = spec.face_size
    face = make_pose(np.array([SIM_BOARD_GAP + w / 2, 0.0, SIM_BOARD_DROP]))
    return face @ make_pose(np.array([-w / 2 + spec.margin, -h / 2 + spec.margin, 0.0]))


def sim_board(spec: BoardSpec, px_per_m: float = 4000.0, folder: Path | None = None) -> CalibrationBoard:
    """The :class:`~qdp.sim.scene.CalibrationBoard` of ``spec`` on the simulator's hand
    (:func:`sim_board_in_tool`), its texture written once to ``$QDP_CACHE/calibration/``."""
    key = hashlib.sha1(repr((asdict(spec), px_per_m)).encode()).hexdigest()[:12]
    d = Path(folder) if folder is not None else cache_dir() / "calibration"
    d.mkdir(parents=True, exist_ok=True)
    png = d / f"charuco_{key}.png"
    if not png.is_file():
        tmp = png.with_suffix(f".{time.monotonic_ns()}.png")
        imageio.imwrite(tmp, board_image(spec, px_per_m))
        tmp.replace(png)
    w, h = spec.face_size
    return CalibrationBoard(str(png), (w, h), (SIM_BOARD_GAP + w / 2, 0.0, SIM_BOARD_DROP), (1.0, 0.0, 0.0, 0.0))


__all__ = ["BoardDetection", "BoardSpec", "CV2_HINT", "View", "board_image", "calibrate", "calibration_poses",
           "charuco_board", "collect_views", "detect_board", "move_to", "pose_error", "sim_board",
           "sim_board_in_tool", "solve"]
