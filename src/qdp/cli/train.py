"""``qdp train encoder|decoder``: train QDP's low-level models with a named preset.

A policy folder holds one sub-folder per model: ``encoder/`` and ``decoder_<skill>/``, each a run
folder (``config.json``, ``metrics.jsonl``, ``checkpoints/``, ``model/``) that resumes when the
command is run again.

On several GPUs (or CPU processes) the same command runs under a launcher, one process per device
(:mod:`qdp.training.loop` says how batch, learning rate and precision behave)::

    accelerate launch --multi_gpu --num_processes 2 -m qdp.cli.main train decoder --store S --preset paper
    torchrun --nproc_per_node 2 -m qdp.cli.main train decoder --store S --preset paper
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from qdp.assembly.skills import Skill


def _overrides(args) -> dict:
    return {"steps": args.steps, "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed,
            "device": args.device, "num_workers": args.workers, "threads": args.threads,
            "grad_accum": args.grad_accum, "distributed": args.distributed, "mixed_precision": args.mixed_precision}


def _report(obj) -> None:
    """Print the result once: under a multi-process launcher only rank 0 prints."""
    from qdp.training.loop import process_rank

    if process_rank() == 0:
        print(json.dumps(obj, indent=1))


def _cmd_encoder(args: argparse.Namespace) -> int:
    from qdp.policies.qdp.config import get_preset, override
    from qdp.policies.qdp.train import train_encoder

    p = get_preset(args.preset)
    shape = {"--rotation": args.rotation, "--points": args.points, "--[no-]query": args.query,
             "--frame": args.frame, "--pool": args.pool, "--[no-]refine": args.refine}
    if args.init and any(v is not None for v in shape.values()):
        given = [k for k, v in shape.items() if v is not None]
        raise ValueError(f"--init fine-tunes an existing encoder with its own configuration; drop {given}")
    cfg = override(p.encoder, rotation=args.rotation, n_points=args.points, query=args.query, frame=args.frame,
                   pool=args.pool, refine=args.refine)
    res = train_encoder(args.store, Path(args.out) / "encoder", cfg, override(p.encoder_train, **_overrides(args)),
                        resume=not args.no_resume, progress=not args.quiet, extra_stores=args.extra_store or [],
                        extra_fraction=args.extra_fraction, init=args.init, extra_bound=args.extra_bound)
    _report(res.__dict__)
    return 0


def _cmd_decoder(args: argparse.Namespace) -> int:
    from qdp.policies.qdp.config import get_preset, override
    from qdp.policies.qdp.train import train_decoder

    p = get_preset(args.preset)
    skills = [s.name.lower() for s in Skill] if args.skill == "all" else [Skill.parse(args.skill).name.lower()]
    out = {}
    for sk in skills:
        cfg = override(p.decoder_for(sk), rotation=args.rotation,
                       held_offset_std=tuple(args.held_offset_std) if args.held_offset_std else None)
        res = train_decoder(args.store, sk, Path(args.out) / f"decoder_{sk}", cfg,
                            override(p.decoder_train_for(sk), **_overrides(args)), resume=not args.no_resume,
                            progress=not args.quiet)
        out[sk] = res.__dict__
    _report(out)
    return 0


def _cmd_baseline(args: argparse.Namespace) -> int:
    from qdp.policies.baselines import presets, train_baseline
    from qdp.policies.qdp.config import override

    try:
        cfg, tcfg = presets(args.model)[args.preset]
    except KeyError:
        raise ValueError(f"unknown preset {args.preset!r} for {args.model}; choose one of {sorted(presets(args.model))}") from None
    cfg = override(cfg, n_points=args.points)
    skills = None if args.skill == "all" else [args.skill]
    name = args.model if skills is None else f"{args.model}_{args.skill}"
    res = train_baseline(args.model, args.store, Path(args.out) / name, cfg, override(tcfg, **_overrides(args)),
                         resume=not args.no_resume, progress=not args.quiet, skills=skills)
    _report(res.__dict__)
    return 0


def register(sub) -> None:
    from qdp.policies.qdp.config import FRAMES, POOLS, PRESETS, ROTATIONS
    from qdp.training.config import DISTRIBUTED, MIXED_PRECISION

    t = sub.add_parser("train", help="train QDP's encoder or skill decoders from a demonstration store")
    tsub = t.add_subparsers(dest="model", required=True)

    def common(q, rotation: bool = False):
        q.add_argument("--store", required=True, help="demonstration store (qdp collect)")
        q.add_argument("--out", default="runs/qdp", help="policy folder (default runs/qdp)")
        q.add_argument("--preset", default="cpu", choices=sorted(PRESETS), help="named preset (default cpu)")
        if rotation:
            q.add_argument("--rotation", default=None, choices=list(ROTATIONS), help="rotation form (default: preset's)")
        q.add_argument("--steps", type=int, default=None, help="override the preset's optimiser steps")
        q.add_argument("--batch-size", type=int, default=None)
        q.add_argument("--lr", type=float, default=None)
        q.add_argument("--seed", type=int, default=None)
        q.add_argument("--device", default=None, help="auto (GPU when present) | cpu | cuda | cuda:1")
        q.add_argument("--workers", type=int, default=None, help="data-loader worker processes")
        q.add_argument("--threads", type=int, default=None, help="torch CPU threads (per process)")
        q.add_argument("--grad-accum", type=int, default=None, metavar="N",
                       help="micro-batches per optimiser step (default 1); effective batch = batch size x "
                            "processes x N; the learning rate is not scaled (pass --lr)")
        q.add_argument("--distributed", default=None, choices=list(DISTRIBUTED),
                       help="auto (default): Hugging Face accelerate when started by `accelerate launch` / torchrun "
                            "with several processes or with --mixed-precision; accelerate: always; none: the plain "
                            "single-device loop")
        q.add_argument("--mixed-precision", default=None, choices=list(MIXED_PRECISION),
                       help="no (default) | bf16 (GPUs that support it) | fp16 (GPU, with loss scaling); "
                            "through accelerate")
        q.add_argument("--no-resume", action="store_true", help="start from scratch even if the run folder holds checkpoints (they are overwritten)")
        q.add_argument("--quiet", action="store_true")

    e = tsub.add_parser("encoder", help="the query-centric encoder (all skills, synthetic clouds)")
    common(e, rotation=True)
    e.add_argument("--points", type=int, default=None, help="points per cloud (default: preset's)")
    e.add_argument("--frame", default=None, choices=list(FRAMES),
                   help="regress in the world frame (paper) or relative to the end-effector")
    e.add_argument("--pool", default=None, choices=list(POOLS), help="PointNet pooling (default: preset's)")
    e.add_argument("--refine", action=argparse.BooleanOptionalAction, default=None,
                   help="with (--refine) or without (--no-refine, the paper's encoder) the local refinement stage "
                        "(default: the preset's; cpu: with)")
    e.add_argument("--query", action=argparse.BooleanOptionalAction, default=None,
                   help="--no-query: the w/o query ablation (estimate all parts jointly, read out the queried one)")
    e.add_argument("--extra-store", action="append", default=None, metavar="STORE",
                   help="a store of on-policy states (qdp collect-states) to mix in; repeatable")
    e.add_argument("--extra-fraction", type=float, default=0.5,
                   help="share of training samples drawn from the extra stores (default 0.5)")
    e.add_argument("--extra-bound", type=float, default=1.5,
                   help="drop extra-store steps whose normalised targets leave [-B, B] (default 1.5)")
    e.add_argument("--init", default=None, metavar="ENCODER",
                   help="fine-tune this exported encoder (e.g. runs/qdp_sq/encoder) instead of starting afresh")
    e.set_defaults(func=_cmd_encoder)
    d = tsub.add_parser("decoder", help="a skill's diffusion action decoder (or all four)")
    common(d, rotation=True)
    d.add_argument("--skill", default="all", help="stabilize | grasp | insert | screw | all")
    d.add_argument("--held-offset-std", type=float, nargs=2, default=None, metavar=("XY", "Z"),
                   help="in-hand offset augmentation (metres, e.g. 0.004 0.003): windows whose gripper stays "
                        "closed move the held part by a random offset and the actions by its opposite; "
                        "meant for --skill insert (default: the preset's; cpu: 0.004 0.003 for insert, off for "
                        "the other skills; 0 0 turns it off)")
    d.set_defaults(func=_cmd_decoder)
    for kind, text in (("bc", "the BC baseline (cloud + proprioception -> action chunk, regression)"),
                       ("dp3", "the DP3 baseline (compact point encoder + diffusion decoder)")):
        b = tsub.add_parser(kind, help=text)
        common(b)
        b.add_argument("--points", type=int, default=None, help="points per cloud (default: preset's)")
        b.add_argument("--skill", default="all", choices=["all", "stabilize", "grasp", "insert", "screw"],
                       help=f"all (default): one {kind} model for every skill, in <out>/{kind}; a skill: a model "
                            f"of that skill's windows only, in <out>/{kind}_<skill>, which qdp eval uses for that "
                            f"skill instead of <out>/{kind}")
        b.set_defaults(func=_cmd_baseline)
