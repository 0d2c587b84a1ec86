"""``qdp export`` and ``qdp import``: demonstration stores in other frameworks' formats, models for the Hub.

- ``qdp export lerobot STORE OUT [--no-video] [--camera front] [--size 320x240] [--fps 10]
  [--episodes 0-9,12] [--tasks query|episode]``: a LeRobot v3.0 dataset
- ``qdp export hub FOLDER [--results R.json ...]``: a policy folder's model card and config.json
  (:mod:`qdp.evaluation.model_card`), ready to upload to the Hugging Face Hub as it is
- ``qdp import lerobot DATASET OUT``: a LeRobot v3.0 dataset (as ``qdp export lerobot`` writes it)
  into a new store

The LeRobot commands need pyarrow, the optional extra ``lerobot``. Wired in by ``qdp.cli.main`` through :func:`register`.
"""

from __future__ import annotations

import argparse
import json


def parse_episodes(text: str | None) -> list[int] | None:
    """``"0-3,7"`` -> ``[0, 1, 2, 3, 7]`` (None: all)."""
    if text is None:
        return None
    out: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        try:
            if "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                out += list(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise ValueError(f"--episodes {text!r}: give episode indices and ranges, e.g. 0-9,12") from None
    if len(set(out)) != len(out):
        raise ValueError(f"--episodes {text!r} names an episode twice")
    if not out:
        raise ValueError(f"--episodes {text!r} names no episode")
    return out


def _cmd_export_lerobot(args: argparse.Namespace) -> int:
    from qdp.data.lerobot import export_lerobot

    size = tuple(int(v) for v in args.size.lower().split("x"))[::-1]  # WxH -> (H, W)
    if len(size) != 2 or min(size) < 16 or size[0] % 8 or size[1] % 8:
        raise ValueError(f"--size {args.size}: give WxH, multiples of 8 (the H.264 encoder's blocks)")
    report = export_lerobot(args.store, args.out, episodes=parse_episodes(args.episodes), video=not args.no_video,
                            camera=args.camera, size=size, fps=args.fps, tasks=args.tasks,
                            progress=None if args.quiet else (lambda m: print(m, flush=True)))
    print(json.dumps(report, indent=1))
    return 0


def _cmd_import_lerobot(args: argparse.Namespace) -> int:
    from qdp.data.lerobot import import_lerobot

    report = import_lerobot(args.dataset, args.out, progress=None if args.quiet else (lambda m: print(m, flush=True)))
    print(json.dumps(report, indent=1))
    return 0


def _cmd_export_hub(args: argparse.Namespace) -> int:
    from qdp.evaluation.model_card import export_hub

    notes = None
    if args.notes:
        try:
            with open(args.notes) as f:
                notes = f.read()
        except OSError as e:
            raise ValueError(f"--notes {args.notes}: {e.strerror}; give a readable Markdown file") from None
    print(json.dumps(export_hub(args.folder, args.results, name=args.name, notes=notes, license=args.license),
                     indent=1))
    return 0


def register(subparsers) -> None:
    """Add ``qdp export lerobot`` and ``qdp import lerobot`` to an argparse sub-parsers object."""
    ep = subparsers.add_parser("export", help="write a demonstration store in another framework's format")
    esub = ep.add_subparsers(dest="format", required=True)
    e = esub.add_parser("lerobot", help="a LeRobot v3.0 dataset (parquet frames, metadata, optional camera videos "
                                        "re-rendered from the stored simulator states); needs pyarrow")
    e.add_argument("store", help="the demonstration store")
    e.add_argument("out", help="the dataset folder to create (new or empty)")
    e.add_argument("--no-video", action="store_true",
                   help="no camera video (CPU rendering costs ~0.25 s a frame, ~80 s a one_leg episode)")
    e.add_argument("--camera", default="front", help="the camera to render: observation.images.<camera>")
    e.add_argument("--size", default="320x240", help="video size WxH (multiples of 8)")
    e.add_argument("--fps", type=float, default=None,
                   help="frames per second: the store's control rate (default, 10) or a divisor of it (keeps every "
                        "n-th step)")
    e.add_argument("--episodes", default=None, help="store episodes to export, e.g. 0-9,12 (default: all)")
    e.add_argument("--tasks", default="query", choices=["query", "episode"],
                   help="task text per frame: the sub-task query ('one_leg: insert leg1 into hole1', default) or "
                        "one per episode ('assemble one_leg')")
    e.add_argument("--quiet", action="store_true")
    e.set_defaults(func=_cmd_export_lerobot)
    h = esub.add_parser("hub", help="make a folder of qdp models a Hugging Face Hub model repository: a model card "
                                    "(README.md) and config.json beside the weights (nothing is uploaded)")
    h.add_argument("folder", help="the policy folder (encoder/, decoder_<skill>/), e.g. checkpoints/qdp_cpu_square_table")
    h.add_argument("--results", nargs="*", default=[],
                   help="qdp eval results JSON files made by exactly these weights (their provenance's checksums)")
    h.add_argument("--name", default=None, help="the card's title (default: the folder's name)")
    h.add_argument("--notes", default=None, help="a Markdown file appended to the card's limitations")
    h.add_argument("--license", default="mit")
    h.set_defaults(func=_cmd_export_hub)

    ip = subparsers.add_parser("import", help="read another framework's dataset into a new demonstration store")
    isub = ip.add_subparsers(dest="format", required=True)
    i = isub.add_parser("lerobot", help="a LeRobot v3.0 dataset with the fields qdp needs (as qdp export lerobot "
                                        "writes them); needs pyarrow")
    i.add_argument("dataset", help="the LeRobot dataset folder (meta/info.json, data/, meta/episodes/)")
    i.add_argument("out", help="the store folder to create")
    i.add_argument("--quiet", action="store_true")
    i.set_defaults(func=_cmd_import_lerobot)
