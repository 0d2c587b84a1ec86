"""``qdp deploy``: the hierarchy on an arm and a rig (the simulator's, or a Kinova Gen3 and RealSense cameras)."""

from __future__ import annotations

import argparse
import json


def _safety(args: argparse.Namespace) -> dict:
    d = {"max_speed": args.max_speed, "max_rot_speed": args.max_rot_speed, "max_frame_age_s": args.max_frame_age,
         "max_decisions": args.max_decisions, "max_time_s": args.max_time}
    if args.workspace:
        v = [float(x) for x in args.workspace.split(",")]
        if len(v) != 6:
            raise ValueError(f"--workspace {args.workspace}: give six numbers xmin,ymin,zmin,xmax,ymax,zmax (m, robot base)")
        d["workspace_min"], d["workspace_max"] = tuple(v[:3]), tuple(v[3:])
    return d


def _cmd_deploy(args: argparse.Namespace) -> int:
    if (args.arm == "sim") != (args.rig == "sim"):
        raise ValueError("--arm sim needs --rig sim (the simulator's cameras see the simulator's arm), and a real "
                         "arm needs a real rig (--rig realsense)")
    if args.arm == "sim":
        return _deploy_sim(args)
    return _deploy_hardware(args)


def _deploy_sim(args: argparse.Namespace) -> int:
    from qdp.agent.deploy import SimDeployConfig, deploy_sim

    cfg = SimDeployConfig(furniture=args.furniture, randomness=args.randomness, checkpoints=args.checkpoints,
                          pose_refine=None if args.pose_refine == "none" else args.pose_refine, backend=args.backend,
                          model=args.model, base_url=args.base_url, episodes=args.episodes, seed=args.seed,
                          workers=args.workers, calibration=None if args.calibration in (None, "sim") else args.calibration,
                          dry_run=args.dry_run, safety=_safety(args), max_steps=args.max_steps,
                          frames_every=args.frames_every, max_frames_mb=args.max_frames_mb)
    log = args.log or f"outputs/deploy/sim_{cfg.furniture}_seed{cfg.seed}"
    res = deploy_sim(cfg, log, out=args.out, progress=None if args.quiet else (lambda m: print(m, flush=True)))
    print(json.dumps({k: res[k] for k in ("episodes", "task_success", "task_success_ci95", "outcomes", "per_skill",
                                          "safety", "step_wall_s_median_of_runs")}, indent=1))
    print(f"logs in {log}/seed_<s>/ (qdp replay {log}/seed_{cfg.seed})" + (f"; summary {args.out}" if args.out else ""))
    return 0


def _deploy_hardware(args: argparse.Namespace) -> int:
    from qdp.agent.deploy import DeployConfig, Deployment, low_level_for, planner_for
    from qdp.assembly.furniture import get_furniture
    from qdp.cli.plan import client_factory
    from qdp.planner.segmenter import Sam2Segmenter
    from qdp.robot.calibration_file import RigCalibration
    from qdp.robot.kinova import KortexArm
    from qdp.robot.log import DeployLog
    from qdp.robot.realsense import RealSenseRig
    from qdp.robot.safety import SafetyConfig

    if not args.calibration or args.calibration == "sim":
        raise ValueError("a real rig needs --calibration FILE (written by qdp calibrate)")
    if not args.sam2_checkpoint:
        raise ValueError("a real rig has no instance segmentation: give SAM 2's local weights with --sam2-checkpoint "
                         "PATH (and --sam2-config), installed with pip install 'qdp[sam2]'")
    calib = RigCalibration.load(args.calibration)
    if calib.stabilize_target is None:
        raise ValueError(f"{args.calibration} has no fixture.stabilize_target: measure the fixture's tabletop pose "
                         "in the robot frame and add it (see docs/deploy.md)")
    spec = get_furniture(args.furniture)
    safety = SafetyConfig(**_safety(args))
    low = low_level_for(spec, args.checkpoints, None if args.pose_refine == "none" else args.pose_refine,
                        device=args.device, robot="kinova_gen3" if args.arm == "kinova_gen3" else "panda")
    planner = planner_for(spec, low, client_factory(args)(),
                          segmenter=Sam2Segmenter(args.sam2_checkpoint, args.sam2_config, device=args.device),
                          camera=args.planner_camera)
    log = DeployLog(args.log or "outputs/deploy/hardware", {"arm": args.arm, "rig": args.rig, "calibration": calib.to_dict(),
                                                              "checkpoints": args.checkpoints, "safety": safety.__dict__,
                                                              "dry_run": args.dry_run},
                    max_frames_mb=args.max_frames_mb, frames_every=args.frames_every)
    with KortexArm(ip=args.arm_ip, username=args.arm_user, password=args.arm_password) as arm, \
            RealSenseRig(calib) as rig:
        dep = Deployment(arm, rig, planner, low, calib.stabilize_target, safety,
                         DeployConfig(max_steps=args.max_steps, dry_run=args.dry_run,
                                      planner_camera=args.planner_camera), log=log)
        rec = dep.run(args.seed)
    print(json.dumps({k: rec.as_dict()[k] for k in ("outcome", "stop_reason", "steps", "safety", "step_wall_s")}, indent=1))
    print(f"log in {log.folder} (qdp replay {log.folder})")
    return {"interrupted": 130, "safe_stop": 3, "error": 3}.get(rec.outcome, 0)


def register(sub) -> None:
    from qdp.cli.plan import add_vlm_backend

    d = sub.add_parser("deploy", help="run the hierarchy on an arm and a rig (the simulator's, or a Kinova Gen3 with "
                                      "RealSense cameras), with the safety layer and a replayable log")
    d.add_argument("--arm", default="sim", choices=["sim", "kinova_gen3"])
    d.add_argument("--rig", default="sim", choices=["sim", "realsense"])
    d.add_argument("--calibration", default=None,
                   help="rig calibration JSON (qdp calibrate); 'sim' or none with --rig sim: the simulator's exact poses")
    d.add_argument("--furniture", default="one_leg", choices=["one_leg", "square_table"])
    d.add_argument("--randomness", default="med", choices=["low", "med", "high"], help="sim only")
    d.add_argument("--checkpoints", default="checkpoints/qdp_cpu_square_table", help="QDP's model folder")
    d.add_argument("--pose-refine", default="icp-rig", choices=["icp-rig", "icp", "none"])
    d.add_argument("--seed", type=int, default=0, help="first seed (sim) / the policy's sampling seed")
    d.add_argument("--episodes", type=int, default=1, help="sim only: runs on seeds seed .. seed+episodes-1")
    d.add_argument("--workers", type=int, default=1, help="sim only: processes")
    d.add_argument("--dry-run", action="store_true", help="run everything, command nothing (the arm holds)")
    d.add_argument("--log", default=None, help="log folder (sim: one seed_<s>/ per run; a finished run is not repeated)")
    d.add_argument("--out", default=None, help="sim only: summary JSON (success rate with its 95 %% interval)")
    d.add_argument("--max-steps", type=int, default=5000, help="control steps per run")
    d.add_argument("--max-speed", type=float, default=0.6, help="tool speed limit, m/s (step limit: speed x 0.1 s)")
    d.add_argument("--max-rot-speed", type=float, default=5.0, help="tool rotation speed limit, rad/s")
    d.add_argument("--workspace", default=None, help="tool box xmin,ymin,zmin,xmax,ymax,zmax (m, robot base); "
                                                     "default 0.2,-0.45,0,0.8,0.45,0.5")
    d.add_argument("--max-frame-age", type=float, default=0.25, help="oldest camera frame acted on, s")
    d.add_argument("--max-decisions", type=int, default=30, help="planner decisions per run")
    d.add_argument("--max-time", type=float, default=600.0, help="run length on the loop's clock, s")
    d.add_argument("--frames-every", type=int, default=5, help="log the depth frames and cloud every N steps (0: never)")
    d.add_argument("--max-frames-mb", type=float, default=50.0, help="size cap of the logged frames per run, MB")
    d.add_argument("--arm-ip", default="192.168.1.10", help="kinova_gen3: the arm's address")
    d.add_argument("--arm-user", default="admin")
    d.add_argument("--arm-password", default="admin")
    d.add_argument("--planner-camera", default="front", help="the rig camera whose colour image the planner reads")
    d.add_argument("--sam2-checkpoint", default=None, help="real rig: SAM 2 weights on local disk (the planner's masks)")
    d.add_argument("--sam2-config", default="configs/sam2.1/sam2.1_hiera_s.yaml")
    d.add_argument("--device", default="cpu")
    d.add_argument("--quiet", action="store_true")
    add_vlm_backend(d)
    d.set_defaults(func=_cmd_deploy)
