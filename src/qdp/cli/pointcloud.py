"""``qdp pointcloud``: capture simulated RGB-D frames, preprocess frames into a cloud, show a cloud.

Wired into the ``qdp`` command by :func:`register`; every sub-command parses, calls
:mod:`qdp.perception` and prints a JSON summary.
"""

from __future__ import annotations

import json
from pathlib import Path


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size must be WxH, e.g. 320x240, got {text!r}") from None
    return w, h


def _vec3(text: str):
    try:
        v = [float(t) for t in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 3:
        raise ValueError(f"expected three comma-separated numbers x,y,z (m), got {text!r}")
    return tuple(v)


def _view(args):
    if args.eye or args.target:
        if not (args.eye and args.target):
            raise ValueError("--eye and --target go together")
        return (_vec3(args.eye), _vec3(args.target))
    return args.view


def _env(args):
    from qdp.sim.env import AssemblyEnv

    variants = None
    if getattr(args, "shape_variant", None):
        variants = {p: args.shape_variant for p in ("leg1", "leg2", "leg3", "leg4")}
    w, h = _size(args.size)
    env = AssemblyEnv(furniture=args.furniture, randomness=args.randomness, image_size=(h, w), shape_variants=variants)
    obs, _ = env.reset(seed=args.seed)
    return env, obs


def _cmd_capture(args) -> int:
    from qdp.perception.realrig import write_frames
    from qdp.perception.rendered import frames_from_env

    env, obs = _env(args)
    try:
        frames = frames_from_env(env, tuple(args.cameras.split(",")), rgb=True)
        cal = write_frames(frames, args.out)
    finally:
        env.close()
    truth = {"furniture": args.furniture, "randomness": args.randomness, "seed": args.seed,
             "parts": [env.furniture.parts[i].name for i in range(env.furniture.n_parts)],
             "part_poses": obs["parts"].tolist(), "ee_pos": obs["robot"]["ee_pos"].tolist(),
             "ee_quat": obs["robot"]["ee_quat"].tolist(), "gripper_width": float(obs["robot"]["gripper_width"][0])}
    (Path(args.out) / "scene.json").write_text(json.dumps(truth, indent=1))
    print(json.dumps({"calibration": str(cal), "cameras": [f.name for f in frames], "scene": str(Path(args.out) / "scene.json")}, indent=2))
    return 0


def _cmd_preprocess(args) -> int:
    from qdp.perception.realrig import PipelineConfig, load_frames, preprocess
    from qdp.perception.viz import render_png

    config = PipelineConfig.from_json(args.config)
    frames = load_frames(args.calibration)
    cloud, stats = preprocess(frames, config, n_points=args.n_points, return_stats=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cloud.save(out)
    summary = {"out": str(out), "points": len(cloud), "stats": stats}
    if args.png:
        n_parts = args.n_parts
        render_png(cloud, args.png, n_parts, _view(args), title=f"preprocessed {args.calibration}")
        summary["png"] = args.png
    print(json.dumps(summary, indent=2))
    return 0


def _cmd_show(args) -> int:
    from qdp.perception.types import PointCloud
    from qdp.perception.viz import render_png

    names = None
    if args.npz:
        cloud = PointCloud.load(args.npz)
        n_parts = args.n_parts
        title = f"{args.npz}"
    else:
        from qdp.perception.rendered import RenderedCloud
        from qdp.perception.synthetic import SyntheticCloud

        env, obs = _env(args)
        try:
            if args.source == "synthetic":
                src = SyntheticCloud(env.furniture, args.n_points, table=not args.no_table,
                                     shape_variant=args.shape_variant, seed=args.seed)
            else:
                src = RenderedCloud(env, tuple(args.cameras.split(",")), args.n_points, remove_plane=args.no_table)
            cloud = src.cloud(obs)
        finally:
            env.close()
        n_parts = env.furniture.n_parts
        names = [p.name for p in env.furniture.parts]
        title = f"{args.source} {args.furniture} randomness={args.randomness} seed={args.seed} ({len(cloud)} points)"
    if args.save_npz:
        cloud.save(args.save_npz)
    path = render_png(cloud, args.out, n_parts, _view(args), size=_size(args.image_size), title=title, part_names=names)
    print(json.dumps({"png": str(path), "points": len(cloud), **({"npz": args.save_npz} if args.save_npz else {})}, indent=2))
    return 0


def _add_scene_args(p, size_default="320x240"):
    p.add_argument("--furniture", default="square_table", choices=["square_table", "one_leg"])
    p.add_argument("--randomness", default="med", choices=["low", "med", "high"])
    p.add_argument("--seed", type=int, default=0, help="env reset seed")
    p.add_argument("--size", default=size_default, help="camera image size WxH")


def _add_view_args(p):
    from qdp.perception.viz import VIEWS

    p.add_argument("--view", default="front", choices=sorted(VIEWS), help="named viewpoint of the picture")
    p.add_argument("--eye", default=None, help="custom viewpoint x,y,z (m, world); with --target")
    p.add_argument("--target", default=None, help="point looked at x,y,z (m, world)")


def register(subparsers) -> None:
    """Add ``pointcloud {capture, preprocess, show}`` to the ``qdp`` sub-command parsers."""
    pc = subparsers.add_parser("pointcloud", help="point clouds: capture simulated RGB-D frames, preprocess, show")
    sub = pc.add_subparsers(dest="pointcloud_command", required=True)

    c = sub.add_parser("capture", help="write rendered RGB-D frames + calibration.json of a reset scene")
    _add_scene_args(c)
    c.add_argument("--cameras", default="front,rear,left,right")
    c.add_argument("--out", default="outputs/pointcloud/capture", help="output folder")
    c.set_defaults(func=_cmd_capture)

    p = sub.add_parser("preprocess", help="K RGB-D frames + calibration -> N-point cloud (.npz)")
    p.add_argument("calibration", help="calibration JSON listing the frames (see qdp.perception.realrig.load_frames)")
    p.add_argument("--config", required=True, help="pipeline JSON, e.g. configs/pointcloud/rig_sim.json")
    p.add_argument("--n-points", type=int, default=None, help="override the config's n_points")
    p.add_argument("--out", default="outputs/pointcloud/cloud.npz")
    p.add_argument("--png", default=None, help="also write a picture of the cloud")
    p.add_argument("--n-parts", type=int, default=5, help="parts in the scene (label colours)")
    _add_view_args(p)
    p.set_defaults(func=_cmd_preprocess)

    s = sub.add_parser("show", help="PNG of a scene cloud (synthetic or rendered from a seeded reset, or an .npz)")
    _add_scene_args(s)
    s.add_argument("--source", default="synthetic", choices=["synthetic", "rendered"])
    s.add_argument("--npz", default=None, help="show this cloud file (points, labels) instead of a scene")
    s.add_argument("--n-points", type=int, default=4096)
    s.add_argument("--cameras", default="front,rear,left,right", help="cameras of a rendered cloud")
    s.add_argument("--no-table", action="store_true", help="synthetic: no table points; rendered: remove the table plane")
    s.add_argument("--shape-variant", default=None, choices=["twisted"], help="shape variant of every leg")
    s.add_argument("--n-parts", type=int, default=5, help="parts in the scene of an --npz (label colours)")
    s.add_argument("--image-size", default="640x480", help="picture size WxH")
    s.add_argument("--save-npz", default=None, help="also save the cloud")
    s.add_argument("--out", default="outputs/pointcloud/cloud.png")
    _add_view_args(s)
    s.set_defaults(func=_cmd_show)
