"""``qdp plan`` (one planner episode, step by step, as HTML + PNG strip) and ``qdp eval-planner``
(the high-level evaluation over variants, JSON + Fig.-6-style PNG). Wired in by
``qdp.cli.main`` through :func:`register`."""

from __future__ import annotations

import argparse
import json


def client_factory(args: argparse.Namespace):
    """A function returning a fresh VLM client for the chosen backend (and recording); shared with
    ``qdp demo``."""
    from qdp.planner.openai_client import OpenAIClient
    from qdp.planner.replay import RecordReplayClient
    from qdp.planner.rules import RuleBasedPlanner

    if args.backend == "replay":
        if not args.recording:
            raise ValueError("--backend replay needs --recording DIR (a folder written with --record)")
        RecordReplayClient(args.recording, mode="replay")  # fail early if it does not exist

        def make():
            return RecordReplayClient(args.recording, mode="replay")
    elif args.backend == "openai":
        def make():
            return OpenAIClient(model=args.model, base_url=args.base_url, timeout=args.timeout,
                                max_retries=args.retries)
        make()  # fail early on a missing key
    else:
        def make():
            return RuleBasedPlanner()
    if getattr(args, "record", None):
        inner = make

        def make():
            return RecordReplayClient(args.record, inner=inner(), mode="record")
    return make


def add_vlm_backend(p: argparse.ArgumentParser) -> None:
    """The planner backend options (shared with ``qdp demo``)."""
    p.add_argument("--backend", default="offline", choices=["offline", "openai", "replay"],
                   help="offline: the rule-based scene reasoner (no network, not a VLM); openai: any "
                        "OpenAI-compatible server; replay: answers from a --record folder")
    p.add_argument("--model", default=None, help="model name (default $QDP_VLM_MODEL or gpt-4o)")
    p.add_argument("--base-url", default=None, help="server URL with /v1 (default $QDP_VLM_BASE_URL or OpenAI)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds per VLM request")
    p.add_argument("--retries", type=int, default=3, help="VLM request retries on time-outs and 5xx")
    p.add_argument("--record", default=None, help="record every request and answer into this folder")
    p.add_argument("--recording", default=None, help="folder to replay (--backend replay)")


def _add_backend(p: argparse.ArgumentParser) -> None:
    add_vlm_backend(p)
    p.add_argument("--camera", default="front")
    p.add_argument("--skill-retries", type=int, default=3, help="re-executions of a failed skill from its restored state")


def _cmd_plan(args: argparse.Namespace) -> int:
    from qdp.planner.benchmark import VARIANTS, EpisodeWorld, run_planner_episode
    from qdp.planner.report import write_episode_report
    from qdp.planner.loop import PlannerConfig, VlmPlanner
    from qdp.sim.env import AssemblyEnv

    if args.variant not in VARIANTS:
        raise ValueError(f"unknown variant {args.variant!r}; choose from {list(VARIANTS)}")
    cfg = dict(VARIANTS[args.variant])
    if args.history is not None:
        cfg["history"] = args.history
    make = client_factory(args)
    env = AssemblyEnv(furniture="square_table", randomness=args.randomness, max_episode_steps=10**7)
    world = EpisodeWorld(env, args.seed, args.scenario, args.camera, args.skill_retries)
    planner = VlmPlanner(world.spec, make(), config=PlannerConfig(camera=args.camera, **cfg))
    rec = run_planner_episode(world, planner, args.variant)
    paths = write_episode_report(planner, rec, args.out)
    env.close()
    print(json.dumps({"outcome": rec.outcome, "queries": rec.queries, "perturbation": rec.perturbation,
                      "failure": rec.failure, **paths}, indent=1))
    return 0 if rec.outcome == "success" else 1


def _cmd_eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from qdp.planner.benchmark import SCENARIOS, VARIANTS, evaluate
    from qdp.planner.report import plot_results

    variants = list(VARIANTS) if args.variants == "all" else [v.strip() for v in args.variants.split(",")]
    scenarios = [s.strip() for s in args.scenarios.split(",")]
    for s in scenarios:
        if s not in SCENARIOS:
            raise ValueError(f"unknown scenario {s!r}; choose from {SCENARIOS}")
    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    res = evaluate(client_factory(args), variants, scenarios, args.episodes, seed=args.seed,
                   retries=args.skill_retries, camera=args.camera,
                   progress=None if args.quiet else (lambda m: print(m, flush=True)))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    png = plot_results(res, args.plot or out.with_suffix(".png"))
    print(json.dumps({v: {s: r["success_rate"] for s, r in d.items()} for v, d in res["results"].items()}, indent=1))
    print(f"wrote {out} and {png} in {res['wall_time_s']} s")
    return 0


def register(subparsers) -> None:
    """Add ``plan`` and ``eval-planner`` to the ``qdp`` sub-command parsers."""
    p = subparsers.add_parser("plan", help="run the VLM-PC planner through one episode; HTML + PNG strip of every step")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenario", default="nominal", choices=["nominal", "perturbed"])
    p.add_argument("--variant", default="qdp", help="qdp, 'w/o VLM-PC', 'w/o marks', 'w/o history', n=0..n=5")
    p.add_argument("--history", type=int, default=None, help="override the variant's history length n")
    p.add_argument("--randomness", default="med", choices=["low", "med", "high"])
    p.add_argument("--out", default="outputs/plan", help="output folder (index.html, strip.png, episode.json)")
    _add_backend(p)
    p.set_defaults(func=_cmd_plan)

    e = subparsers.add_parser("eval-planner", help="the high-level evaluation (paper Fig. 6) over planner variants")
    e.add_argument("--episodes", type=int, default=20, help="episodes (seeds) per scenario")
    e.add_argument("--seed", type=int, default=0, help="first seed")
    e.add_argument("--variants", default="all", help="comma-separated variant names, or 'all'")
    e.add_argument("--scenarios", default="nominal,perturbed")
    e.add_argument("--out", default="results/highlevel_offline.json")
    e.add_argument("--plot", default=None, help="PNG path (default: the JSON path with .png)")
    e.add_argument("--quiet", action="store_true")
    _add_backend(e)
    e.set_defaults(func=_cmd_eval)
