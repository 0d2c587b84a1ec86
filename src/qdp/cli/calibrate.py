"""``qdp calibrate``: the static cameras' poses in the robot base frame from a ChArUco board on the
gripper (:mod:`qdp.robot.calibration`), written as the rig's calibration file
(:mod:`qdp.robot.calibration_file`) with a JSON report of the residuals. Wired in by
``qdp.cli.main`` through :func:`add_parser`.

On hardware (``--arm kinova_gen3 --rig realsense --cameras-file FILE``) the board is mounted on
the gripper (held closed), the cameras are named with their serials in ``FILE`` (a calibration
file whose poses are placeholders), the poses are spread around ``--centre`` (robot base frame)
and the result gets the fixture's pose from ``--stabilize-target`` when given. In the simulator
(``--arm sim --rig sim``) the env is built with the board rendered on
the hand, the rig renders colour at ``--image-size`` (the calibration is extrinsic only, so it may
be finer than the policy's 320x240 stream) and delivers placeholder (identity) ``cam_to_world``
poses, which the calibration never reads. The simulator's true camera poses are read only after
the solve, to judge it: the report gets ``truth_error_mm`` / ``truth_error_deg`` per camera.
"""

from __future__ import annotations

import argparse
from pathlib import Path

ARMS = ("sim", "kinova_gen3")
RIGS = ("sim", "realsense")


def _floats(text: str | None, n: int, what: str):
    if text is None:
        return None
    v = [float(x) for x in text.split(",")]
    if len(v) != n:
        raise ValueError(f"{what}: give {n} comma-separated numbers, got {text!r}")
    return v


def _calibrate_hardware(args: argparse.Namespace) -> int:
    import numpy as np

    from qdp.common.files import write_json_atomic
    from qdp.robot.calibration import BoardSpec, calibrate, calibration_poses
    from qdp.robot.calibration_file import RigCalibration
    from qdp.robot.kinova import KortexArm
    from qdp.robot.realsense import RealSenseRig

    if args.arm != "kinova_gen3" or args.rig != "realsense":
        raise ValueError("on hardware use --arm kinova_gen3 --rig realsense (the simulator: --arm sim --rig sim)")
    if not args.cameras_file:
        raise ValueError("--rig realsense needs --cameras-file FILE: a calibration JSON naming each camera and its "
                         "serial (poses may be the identity; they are not read)")
    board = BoardSpec.parse(args.board) if args.board else BoardSpec()
    names = RigCalibration.load(args.cameras_file)
    centre = _floats(args.centre, 3, "--centre") or (0.50, 0.0, 0.14)
    target = _floats(args.stabilize_target, 7, "--stabilize-target")
    out = Path(args.out)
    report_path = Path(args.report) if args.report else out.with_name(out.stem + "_report.json")
    with KortexArm(ip=args.arm_ip, username=args.arm_user, password=args.arm_password) as arm, \
            RealSenseRig(names) as rig:
        poses = calibration_poses(args.poses, centre=centre, seed=args.seed, board=board)
        calib, report = calibrate(arm, rig, board, poses, min_views=args.min_views,
                                  progress=None if args.quiet else (lambda m: print(m, flush=True)))
    cams = tuple(type(c)(c.name, c.cam_to_world, c.intrinsics, names.camera(c.name).serial, c.width, c.height,
                         c.residuals) for c in calib.cameras)
    calib = RigCalibration(cams, None if target is None else np.asarray(target), calib.method, calib.extra)
    calib.save(out)
    write_json_atomic(report_path, {**report, "arm": args.arm, "rig": args.rig})
    print(f"wrote {out} and {report_path} ({report['poses_reached']}/{report['poses']} poses reached)")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    import numpy as np

    from qdp.robot.calibration import (BoardSpec, calibrate, calibration_poses, pose_error, sim_board,
                                       sim_board_in_tool)
    from qdp.robot.calibration_file import CameraCalibration, RigCalibration
    from qdp.common.files import write_json_atomic
    from qdp.robot.sim import SimArm, SimRig
    from qdp.sim.env import AssemblyEnv

    if args.arm != "sim" or args.rig != "sim":
        return _calibrate_hardware(args)
    if args.poses < 3:
        raise ValueError(f"--poses must be at least 3 (10 or more for a good calibration), got {args.poses}")
    size = tuple(int(v) for v in args.image_size.lower().split("x"))[::-1]  # WxH -> (H, W)
    if len(size) != 2 or min(size) < 120:
        raise ValueError(f"--image-size {args.image_size}: give WxH, e.g. 640x480")
    board = BoardSpec.parse(args.board) if args.board else BoardSpec()
    cams = tuple(c.strip() for c in args.cameras.split(",") if c.strip())
    out = Path(args.out)
    report_path = Path(args.report) if args.report else out.with_name(out.stem + "_report.json")

    env = AssemblyEnv(furniture=args.furniture, image_size=size, max_episode_steps=10 ** 7,
                      calibration_board=sim_board(board))
    try:
        arm = SimArm(env)
        arm.reset(seed=args.seed)
        # An uncalibrated rig: placeholder poses (identity) in its frames, never read.
        placeholder = RigCalibration(tuple(CameraCalibration(c, np.eye(4)) for c in cams), method="uncalibrated")
        rig = SimRig(env, cams, rgb=True, calibration=placeholder)
        poses = calibration_poses(args.poses, seed=args.seed, board=board)
        calib, report = calibrate(arm, rig, board, poses, min_views=args.min_views,
                                  progress=None if args.quiet else (lambda m: print(m, flush=True)))
        # Judge (simulator only): the true poses, read after the solve.
        truth = {}
        for c in cams:
            mm, deg = pose_error(calib.camera(c).cam_to_world, env.camera_calibration(c)["cam_to_world"])
            truth[c] = {"truth_error_mm": round(mm, 4), "truth_error_deg": round(deg, 5)}
            report["cameras"][c].update(truth[c])
        env_target = env.unwrapped._stabilize_target
        report["board_in_tool_truth_error"] = dict(zip(
            ("mm", "deg"), (round(v, 5) for v in pose_error(np.array(report["board_in_tool"]), sim_board_in_tool(board)))))
    finally:
        env.close()
    report.update({"arm": args.arm, "rig": args.rig, "image_size": [size[1], size[0]], "seed": args.seed,
                   "calibration_file": str(out)})
    calib = RigCalibration(calib.cameras, np.asarray(env_target), calib.method, calib.extra)  # the simulated fixture
    calib.save(out)
    write_json_atomic(report_path, report)
    rows = []
    for c in cams:
        r = report["cameras"][c]
        rows.append(f"{c:>6}: {r['views']:2d} views, reprojection {r['reprojection_px_median']:.3f} px median "
                    f"({r['reprojection_px_max']:.3f} max), pose residual {r['pose_residual_mm_median']:.2f} mm / "
                    f"{r['pose_residual_deg_median']:.3f} deg median ({r['pose_residual_mm_max']:.2f} mm / "
                    f"{r['pose_residual_deg_max']:.3f} deg max)"
                    + (f"; truth error {r['truth_error_mm']:.2f} mm / {r['truth_error_deg']:.3f} deg" if c in truth else ""))
    print("\n".join(rows))
    print(f"wrote {out} and {report_path} ({report['poses_reached']}/{report['poses']} poses reached, "
          f"{report['wall_s']} s)")
    return 0


def add_parser(subparsers) -> None:
    """Add ``qdp calibrate`` to the ``qdp`` sub-command parsers."""
    p = subparsers.add_parser("calibrate", help="find each static camera's pose in the robot base frame from a "
                                                "ChArUco board carried by the gripper (eye-to-hand)")
    p.add_argument("--arm", default="sim", choices=list(ARMS), help="the arm that carries the board")
    p.add_argument("--rig", default="sim", choices=list(RIGS), help="the cameras to calibrate")
    p.add_argument("--out", default="outputs/calibration/rig_calibration.json", help="the calibration JSON to write")
    p.add_argument("--report", default=None, help="the report JSON (default <out stem>_report.json next to --out)")
    p.add_argument("--poses", type=int, default=12, help="arm poses to show the board from (10 or more)")
    p.add_argument("--seed", type=int, default=0, help="seeds the poses (and the simulated scene)")
    p.add_argument("--board", default=None,
                   help="ChArUco board 'SXxSY[,square_m[,marker_m[,DICT]]]' (default 5x4,0.036,0.027,DICT_4X4_50)")
    p.add_argument("--cameras", default="front,rear,left,right", help="comma-separated cameras to calibrate")
    p.add_argument("--min-views", type=int, default=4, help="views of the board each camera needs")
    p.add_argument("--image-size", default="640x480",
                   help="WxH the simulated cameras render at for the calibration (extrinsics only)")
    p.add_argument("--furniture", default="one_leg", choices=["one_leg", "square_table"],
                   help="the simulated scene (sim only)")
    p.add_argument("--quiet", action="store_true", help="no line per pose")
    p.add_argument("--cameras-file", default=None, help="realsense: a calibration JSON naming the cameras and serials")
    p.add_argument("--centre", default=None, help="x,y,z (m, robot base) the board's poses spread around "
                                                  "(default 0.5,0,0.14: the simulated workspace)")
    p.add_argument("--stabilize-target", default=None,
                   help="x,y,z,qw,qx,qy,qz: the fixture's tabletop pose (robot base), written into the file")
    p.add_argument("--arm-ip", default="192.168.1.10", help="kinova_gen3: the arm's address")
    p.add_argument("--arm-user", default="admin")
    p.add_argument("--arm-password", default="admin")
    p.set_defaults(func=_cmd_calibrate)


register = add_parser  # the name the other sub-command modules use

__all__ = ["add_parser", "register"]
