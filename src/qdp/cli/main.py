"""The ``qdp`` command line. Sub-commands stay thin: they parse, call the library, print."""

from __future__ import annotations

import argparse
import json
import sys

from qdp.cli.eval import add_ray_argument


def _cmd_demo(args: argparse.Namespace) -> int:
    from qdp.agent.demo import run_demo
    from qdp.cli.plan import client_factory

    size = tuple(int(v) for v in args.size.lower().split("x"))[::-1]  # WxH -> (H, W)
    if len(size) != 2 or size[0] < 120 or size[1] < 160:
        raise ValueError(f"--size {args.size}: give WxH of at least 160x120 (smaller images lose the planner's "
                         f"marks of the legs)")
    tasks = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    for t in tasks:
        if t not in ("one_leg", "square_table"):
            raise ValueError(f"unknown task {t!r} in --tasks; choose one_leg and/or square_table")
    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    summary = run_demo(args.out, tasks=tasks, episodes=args.episodes, seed=args.seed, randomness=args.randomness,
                       robot=args.robot, low_level=args.low_level, checkpoints=args.checkpoints,
                       pose_refine=None if args.pose_refine == "none" else args.pose_refine, cloud=args.cloud,
                       make_client=client_factory(args), camera=args.camera, image_size=size,
                       video=not args.no_video, video_every=args.video_every,
                       progress=None if args.quiet else (lambda m: print(m, flush=True)))
    brief = {t: {"success_rate": v["success_rate"], "legs_assembled": v["legs_assembled"],
                 "per_skill": {s: f"{x['successes']}/{x['attempts']}" for s, x in v["per_skill"].items()}}
             for t, v in summary["tasks"].items()}
    print(json.dumps(brief, indent=1))
    print(f"wrote {args.out}/summary.json" + ("" if args.no_video else f" and the videos in {args.out}/")
          + f" in {summary['wall_time_s']} s")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    """Write a PNG of each camera at reset, to look at a scene."""
    from pathlib import Path

    import imageio.v2 as imageio
    import numpy as np

    from qdp.sim.env import AssemblyEnv

    env = AssemblyEnv(furniture=args.furniture, randomness=args.randomness, image_size=(480, 640))
    env.reset(seed=args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for cam in args.cameras.split(","):
        fr = env.render_camera(cam)
        seg = (fr.segmentation * (255 // (env.furniture.n_parts + 1))).astype(np.uint8)
        img = np.concatenate([fr.rgb, np.repeat(seg[..., None], 3, axis=2)], axis=1)
        imageio.imwrite(out / f"{cam}.png", img)
        print(out / f"{cam}.png")
    env.close()
    return 0


def _cmd_collect(args: argparse.Namespace) -> int:
    import numpy as np

    from qdp.data.collect import CollectConfig, JitterConfig, collect
    from qdp.data.store import check_out_path

    check_out_path(args.out)  # StoreError (exit 2) for a regular file or a folder of other files
    cfg = CollectConfig(
        furniture=args.furniture, randomness=args.randomness, episodes=args.episodes, seed=args.seed,
        workers=args.workers, keep_failed=args.keep_failed, ray=args.ray, robot=args.robot,
        jitter=JitterConfig(pos=args.jitter_pos, yaw=float(np.deg2rad(args.jitter_yaw_deg)), enabled=not args.no_jitter),
    )
    summary = collect(cfg, args.out, progress=not args.quiet)
    print(json.dumps(summary, indent=2))
    return 0


def _cmd_collect_states(args: argparse.Namespace) -> int:
    from qdp.evaluation.onpolicy import StateCollectConfig, collect_states

    cfg = StateCollectConfig(policy_dir=args.policy_dir, encoder_dir=args.encoder_dir, furniture=args.furniture,
                             randomness=args.randomness, episodes=args.episodes, seed=args.seed, envs=args.envs,
                             workers=args.workers, chunk=args.chunk, expert_prefix=not args.no_expert_prefix,
                             cloud=args.cloud, ray=args.ray)
    summary = collect_states(cfg, args.out, progress=not args.quiet)
    print(json.dumps(summary, indent=2))
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from qdp.data.replay import replay_episode
    from qdp.robot.log import is_deploy_log, render_log_video, summarize_log

    if is_deploy_log(args.store):  # a qdp deploy log: no simulator state, the frames the loop saw
        print(json.dumps(summarize_log(args.store), indent=1))
        if not args.no_video:
            from pathlib import Path

            print(render_log_video(args.store, args.out or Path(args.store) / "frames.mp4"))
        return 0

    report = replay_episode(args.store, args.episode, camera=args.camera, out=args.out,
                            size=tuple(int(v) for v in args.size.lower().split("x"))[::-1])
    print(json.dumps(report, indent=2))
    return 0 if report["states_reproduce_poses"] else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="qdp", description="Query-Centric Diffusion Policy for furniture assembly")
    sub = p.add_subparsers(dest="command", required=True)

    from qdp.cli.eval import add_cloud_argument, add_robot_argument
    from qdp.cli.plan import add_vlm_backend

    d = sub.add_parser("demo", help="the main job: the hierarchy (planner + QDP) assembles one_leg, then "
                                    "square_table; videos with the Set-of-Mark overlay + a per-skill summary")
    d.add_argument("--out", default="outputs/demo", help="output folder (default: outputs/demo)")
    d.add_argument("--tasks", default="one_leg,square_table", help="comma-separated tasks, run in this order")
    d.add_argument("--episodes", type=int, default=1, help="episodes per task (seeds --seed, --seed+1, ...)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--randomness", default="med", choices=["low", "med", "high"])
    add_robot_argument(d)
    d.add_argument("--low-level", default="qdp", choices=["qdp", "qdp-a", "bc", "dp3", "expert"],
                   help="qdp: encoder + decoders; qdp-a: decoders on true states; expert: the scripted FSM")
    d.add_argument("--checkpoints", default="checkpoints/qdp_cpu_square_table",
                   help="model folder (encoder/, decoder_<skill>/; bc/ or dp3/ for the baselines)")
    d.add_argument("--pose-refine", default="icp-rig", choices=["icp-rig", "icp", "none"],
                   help="qdp: fit the parts' meshes to the cloud from the encoder's estimates: icp-rig (default; "
                        "for camera clouds: only faces the cameras see, a wide tabletop search, starts in the "
                        "fingers), icp (for --cloud synthetic, as qdp eval-hierarchy) or none (the encoder's "
                        "estimates as they are: the paper's low level)")
    d.add_argument("--camera", default="front", help="the planner's camera (also the video's)")
    d.add_argument("--size", default="320x240", help="camera image size WxH (at least 160x120)")
    d.add_argument("--video-every", type=int, default=4, help="render a video frame every N control steps")
    d.add_argument("--no-video", action="store_true", help="skip the videos (summary only; much faster)")
    d.add_argument("--quiet", action="store_true")
    add_cloud_argument(d, "rendered")
    add_vlm_backend(d)
    d.set_defaults(func=_cmd_demo)

    c = sub.add_parser("collect", help="collect scripted demonstrations into a Zarr store (resumable)")
    c.add_argument("--furniture", default="square_table", choices=["square_table", "one_leg"])
    c.add_argument("--episodes", type=int, default=300, help="kept episodes the store should hold")
    c.add_argument("--randomness", default="med", choices=["low", "med", "high"])
    c.add_argument("--seed", type=int, default=0, help="seed of the first episode; episode k uses seed + k")
    c.add_argument("--workers", type=int, default=2, help="parallel worker processes")
    add_ray_argument(c)
    c.add_argument("--out", required=True, help="store folder (created, or resumed when it exists)")
    c.add_argument("--keep-failed", action="store_true", help="also store episodes whose task failed")
    add_robot_argument(c)
    c.add_argument("--jitter-pos", type=float, default=0.001, help="per-step jitter of part positions, m")
    c.add_argument("--jitter-yaw-deg", type=float, default=0.5, help="per-step jitter of part yaw, degrees")
    c.add_argument("--no-jitter", action="store_true")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=_cmd_collect)

    cs = sub.add_parser("collect-states", help="record the states a learned QDP policy visits (on-policy data for "
                                               "qdp train encoder --extra-store; resumable)")
    cs.add_argument("--policy-dir", required=True, help="folder of qdp train (encoder/, decoder_<skill>/)")
    cs.add_argument("--encoder-dir", default=None, help="take encoder/ from this folder instead (a later round)")
    cs.add_argument("--furniture", default="one_leg", choices=["square_table", "one_leg"])
    cs.add_argument("--randomness", default="med", choices=["low", "med", "high"])
    cs.add_argument("--episodes", type=int, default=100, help="episodes to attempt (seeds --seed, --seed+1, ...)")
    cs.add_argument("--seed", type=int, default=30000, help="first seed (keep apart from evaluation seeds, 20000+)")
    cs.add_argument("--envs", type=int, default=5, help="environments per worker, batched inference")
    cs.add_argument("--workers", type=int, default=2, help="parallel worker processes")
    add_ray_argument(cs)
    cs.add_argument("--chunk", type=int, default=10,
                    help="episodes a worker rolls out at a time, stored together when it returns (a kill loses the "
                         "chunks in flight); each chunk's policy draws its noise from its first seed")
    cs.add_argument("--no-expert-prefix", action="store_true",
                    help="the learned policy runs every episode from the start (default: the scripted expert "
                         "first executes a random number of the episode's queries)")
    cs.add_argument("--out", required=True, help="store folder (created, or resumed when it exists)")
    cs.add_argument("--quiet", action="store_true", help="no progress bar")
    add_cloud_argument(cs, "synthetic")
    cs.set_defaults(func=_cmd_collect_states)

    p_rep = sub.add_parser("replay", help="render a stored episode by restoring its simulator states, or show a "
                                          "qdp deploy log (its summary and a video of the frames it kept)")
    p_rep.add_argument("store", help="a demonstration store, or a qdp deploy log folder")
    p_rep.add_argument("--no-video", action="store_true", help="deploy log: the summary only")
    p_rep.add_argument("--episode", type=int, default=0)
    p_rep.add_argument("--camera", default="front")
    p_rep.add_argument("--size", default="320x240", help="video size WxH")
    p_rep.add_argument("--out", default=None, help="mp4 path (default: <store>_ep<k>_<camera>.mp4 beside the store)")
    p_rep.set_defaults(func=_cmd_replay)

    r = sub.add_parser("render", help="write PNGs (RGB | segmentation) of the scene's cameras at reset")
    r.add_argument("--furniture", default="square_table", choices=["square_table", "one_leg"])
    r.add_argument("--randomness", default="med", choices=["low", "med", "high"])
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--cameras", default="front,rear,left,right,wrist")
    r.add_argument("--out", default="outputs/render")
    r.set_defaults(func=_cmd_render)

    from qdp.cli import calibrate as _calibrate
    from qdp.cli import deploy as _deploy
    from qdp.cli import eval as _eval
    from qdp.cli import export as _export
    from qdp.cli import plan as _plan
    from qdp.cli import pointcloud as _pointcloud
    from qdp.cli import report as _report
    from qdp.cli import train as _train

    _calibrate.register(sub)
    _deploy.register(sub)
    _eval.register(sub)
    _export.register(sub)
    _plan.register(sub)
    _pointcloud.register(sub)
    _report.register(sub)
    _train.register(sub)
    return p


def _ensure_derived_assets() -> None:
    """Export the hand geometry perception reads when this machine's cache lacks it (once, ~1 s
    per robot)."""
    from qdp.common.cache import hand_file

    for robot in ("panda", "kinova_gen3"):
        if not hand_file(robot).is_file():
            from qdp.sim.hand_geometry import ensure_hand_file

            ensure_hand_file(robot)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        _ensure_derived_assets()
        return int(args.func(args))
    except (ValueError, KeyError, IndexError, FileNotFoundError) as e:
        print(f"qdp {args.command}: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # StoreError, MissingAssetError, rendering set-up
        print(f"qdp {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # SIGINT; SIGTERM where a command turns it into one (qdp collect)
        print(f"qdp {args.command}: {e or 'interrupted'}", file=sys.stderr)
        return 128 + int(getattr(e, "signum", 2))


if __name__ == "__main__":
    sys.exit(main())
