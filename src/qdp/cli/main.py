"""The ``qdp`` command line. Sub-commands stay thin: they parse, call the library, print."""

from __future__ import annotations

import argparse
import json
import sys


def _cmd_demo(args: argparse.Namespace) -> int:
    from qdp.evaluation.demo import run_hardcoded_demo

    size = tuple(int(v) for v in args.size.lower().split("x"))[::-1]  # WxH -> (H, W)
    summary = run_hardcoded_demo(
        args.out, seed=args.seed, hole=args.hole, cameras=tuple(args.cameras.split(",")),
        image_size=size, video=not args.no_video,
    )
    print(json.dumps(summary, indent=2))
    return 0 if summary["success"] else 1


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

    cfg = CollectConfig(
        furniture=args.furniture, randomness=args.randomness, episodes=args.episodes, seed=args.seed,
        workers=args.workers, keep_failed=args.keep_failed,
        jitter=JitterConfig(pos=args.jitter_pos, yaw=float(np.deg2rad(args.jitter_yaw_deg)), enabled=not args.no_jitter),
    )
    summary = collect(cfg, args.out, progress=not args.quiet)
    print(json.dumps(summary, indent=2))
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from qdp.data.replay import replay_episode

    report = replay_episode(args.store, args.episode, camera=args.camera, out=args.out,
                            size=tuple(int(v) for v in args.size.lower().split("x"))[::-1])
    print(json.dumps(report, indent=2))
    return 0 if report["states_reproduce_poses"] else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="qdp", description="Query-Centric Diffusion Policy for furniture assembly")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run the main job: one_leg assembled by the hard-coded motion, video + summary")
    d.add_argument("--out", default="outputs/demo", help="output folder (default: outputs/demo)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--hole", default="hole3", help="hole to screw leg4 into (hole1..hole4)")
    d.add_argument("--cameras", default="front,right", help="comma-separated cameras for the video")
    d.add_argument("--size", default="320x240", help="per-camera video size WxH")
    d.add_argument("--no-video", action="store_true", help="skip rendering (summary only)")
    d.set_defaults(func=_cmd_demo)

    c = sub.add_parser("collect", help="collect scripted demonstrations into a Zarr store (resumable)")
    c.add_argument("--furniture", default="square_table", choices=["square_table", "one_leg"])
    c.add_argument("--episodes", type=int, default=300, help="kept episodes the store should hold")
    c.add_argument("--randomness", default="med", choices=["low", "med", "high"])
    c.add_argument("--seed", type=int, default=0, help="seed of the first episode; episode k uses seed + k")
    c.add_argument("--workers", type=int, default=2, help="parallel worker processes")
    c.add_argument("--out", required=True, help="store folder (created, or resumed when it exists)")
    c.add_argument("--keep-failed", action="store_true", help="also store episodes whose task failed")
    c.add_argument("--jitter-pos", type=float, default=0.001, help="per-step jitter of part positions, m")
    c.add_argument("--jitter-yaw-deg", type=float, default=0.5, help="per-step jitter of part yaw, degrees")
    c.add_argument("--no-jitter", action="store_true")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=_cmd_collect)

    p_rep = sub.add_parser("replay", help="render a stored episode by restoring its simulator states")
    p_rep.add_argument("store")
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

    from qdp.cli import eval as _eval
    from qdp.cli import plan as _plan
    from qdp.cli import pointcloud as _pointcloud
    from qdp.cli import report as _report
    from qdp.cli import train as _train

    _eval.register(sub)
    _plan.register(sub)
    _pointcloud.register(sub)
    _report.register(sub)
    _train.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ValueError, KeyError, IndexError, FileNotFoundError) as e:
        print(f"qdp {args.command}: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # StoreError, MissingAssetError, rendering set-up
        print(f"qdp {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
