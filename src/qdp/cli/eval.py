"""``qdp eval``: evaluate a policy with the paper's protocol (resumable), optionally with videos."""

from __future__ import annotations

import argparse
import json


def add_ray_argument(parser) -> None:
    """``--ray ADDRESS``, the same on every command that rolls out episodes (execution only)."""
    parser.add_argument("--ray", default=None, metavar="ADDRESS",
                        help="run the episodes on a Ray cluster (pip install 'qdp[ray]'): \"auto\" for a running cluster "
                             "(ray start; $RAY_ADDRESS), HOST:PORT or ray://HOST:PORT for a cluster's head, \"local:N\" to "
                             "start a local instance of N CPUs; --workers actors (execution only: the same seeds and results)")


def _cmd_eval(args: argparse.Namespace) -> int:
    from qdp.evaluation.harness import EvalConfig, evaluate, record_videos

    cfg = EvalConfig(policy=args.policy, policy_dir=args.policy_dir, encoder_dir=args.encoder_dir, name=args.name, label=args.label,
                     furniture=args.furniture, randomness=args.randomness, rollouts=args.rollouts,
                     repetitions=args.repetitions, envs=args.envs, workers=args.workers, seed=args.seed,
                     breakdown=args.breakdown, checkpoint_step=args.checkpoint_step,
                     encoder_step=args.encoder_step, action_steps=args.action_steps,
                     inference_steps=args.inference_steps, timestep_spacing=args.timestep_spacing,
                     hold_until_at_hole=args.hold_until_at_hole,
                     pose_refine=None if args.pose_refine == "none" else args.pose_refine,
                     jit=args.jit, row=None if args.row == "none" else args.row, cloud=args.cloud,
                     termination=args.termination, done_progress=args.done_progress, ray=args.ray,
                     robot=args.robot, cloud_gripper=args.cloud_gripper)
    out = args.out or f"results/eval/{cfg.name}_{cfg.furniture}_{cfg.randomness}.json"
    res = evaluate(cfg, out, progress=not args.quiet)
    if args.videos:
        for p in record_videos(cfg, args.videos, args.video_dir or f"outputs/eval/{cfg.name}"):
            print(p)
    summary = {s: (None if v["mean"] is None else f"{v['mean']:.2f} ± {v['std']:.2f}") for s, v in res["per_skill"].items()}
    print(json.dumps({"row": cfg.label, "per_skill": summary, "task_success": res["task_success"]["mean"],
                      "failure_causes": res["failure_causes"], "out": out}, indent=1))
    return 0


def _cmd_eval_hierarchy(args: argparse.Namespace) -> int:
    from qdp.agent.evaluate import HierarchyEvalConfig, evaluate_hierarchy

    cfg = HierarchyEvalConfig(furniture=args.furniture, randomness=args.randomness, low_level=args.low_level,
                              checkpoints=None if args.low_level == "expert" else args.checkpoints,
                              backend=args.backend, model=args.model, base_url=args.base_url, episodes=args.episodes,
                              seed=args.seed, max_queries=args.max_queries, max_steps=args.max_steps,
                              max_failures=args.max_failures,
                              pose_refine=None if args.pose_refine == "none" else args.pose_refine,
                              workers=args.workers, cloud=args.cloud, ray=args.ray)
    out = args.out or f"results/hierarchy/{cfg.low_level}_{cfg.furniture}_{cfg.randomness}.json"
    res = evaluate_hierarchy(cfg, out, progress=not args.quiet)
    print(json.dumps({"legs_assembled_at_least": res["legs_assembled_at_least"], "task_success": res["task_success"],
                      "outcomes": res["outcomes"],
                      "per_skill": {s: v["success_rate"] for s, v in res["per_skill"].items()}, "out": out}, indent=1))
    return 0


ROBOT_NAMES = ["panda", "kinova_gen3"]
"""The robots of :data:`qdp.sim.robots.ROBOTS` (tests/cli keeps the two lists equal)."""


def add_robot_argument(parser) -> None:
    """``--robot panda|kinova_gen3``, the same in every command that simulates an arm."""
    parser.add_argument("--robot", default="panda", choices=ROBOT_NAMES,
                        help="the simulated arm: panda (Franka Panda, the training arm) or kinova_gen3 (Kinova Gen3 "
                             "with a Robotiq 2F-85, the paper's real robot)")


def add_cloud_argument(parser, default: str) -> None:
    """``--cloud synthetic|rendered``, the same in every command that runs a learned low level."""
    parser.add_argument("--cloud", default=default, choices=["synthetic", "rendered"],
                        help=f"where the low level's cloud comes from (default {default}): synthetic (the paper's "
                             "simulation protocol, composed from the simulator's true part poses) or rendered (the "
                             "deployable path: the four depth cameras through the rig pipeline; the policy sees "
                             "only proprioception and time-stamped frames)")


def register(sub) -> None:
    from qdp.evaluation.policies import POLICY_KINDS  # not the harness: `qdp --help` loads no MuJoCo

    h = sub.add_parser("eval-hierarchy", help="evaluate the whole hierarchy (planner + low level): legs assembled "
                                              "over N episodes (resumable)")
    h.add_argument("--furniture", default="square_table", choices=["one_leg", "square_table"])
    h.add_argument("--randomness", default="med", choices=["low", "med", "high"])
    h.add_argument("--low-level", default="qdp", choices=["qdp", "qdp-a", "bc", "dp3", "expert"])
    h.add_argument("--checkpoints", default="checkpoints/qdp_cpu_square_table")
    h.add_argument("--backend", default="offline", choices=["offline", "openai"])
    h.add_argument("--model", default=None, help="VLM model name (openai backend)")
    h.add_argument("--base-url", default=None, help="OpenAI-compatible server URL with /v1")
    h.add_argument("--episodes", type=int, default=50)
    h.add_argument("--seed", type=int, default=20_000, help="episodes use seeds seed, seed+1, ...")
    h.add_argument("--max-queries", type=int, default=30, help="planner decisions per episode")
    h.add_argument("--max-steps", type=int, default=5000, help="control steps per episode")
    h.add_argument("--max-failures", type=int, default=4,
                   help="end an episode after this many failed skills in a row (simulator's verdict)")
    h.add_argument("--workers", type=int, default=2)
    add_ray_argument(h)
    h.add_argument("--out", default=None, help="results JSON (default results/hierarchy/<low>_<furniture>_<rand>.json)")
    h.add_argument("--quiet", action="store_true")
    h.add_argument("--pose-refine", default="icp", choices=["icp", "icp-rig", "none"],
                   help="qdp: fit the parts' meshes to the cloud from the encoder's estimates (icp, default; "
                        "icp-rig for --cloud rendered: only faces the cameras see, a wide tabletop search, starts "
                        "in the fingers) or use the encoder's estimates as they are (none, the paper's low level "
                        "and qdp eval's default)")
    add_cloud_argument(h, "synthetic")
    h.set_defaults(func=_cmd_eval_hierarchy)

    e = sub.add_parser("eval", help="evaluate a policy per skill with the paper's protocol (resumable)")
    e.add_argument("--policy", default="qdp", choices=list(POLICY_KINDS),
                   help="qdp: encoder + decoders; qdp-a: decoders on true states; expert: the scripted FSM")
    e.add_argument("--policy-dir", default="checkpoints/qdp_cpu_square_table",
                   help="model folder: the shipped one (default) or one written by qdp train (ablations: their "
                        "own); unused by the expert")
    e.add_argument("--encoder-dir", default=None,
                   help="folder holding encoder/ when it is not --policy-dir (e.g. the w/o query ablation)")
    e.add_argument("--name", default=None, help="row name (default: policy[-breakdown])")
    e.add_argument("--label", default=None, help="row label in tables (e.g. 'QDP w/o rot-inv')")
    e.add_argument("--row", default=None,
                   help="the paper's Table 1 row this result fills (bc, dp3, qdp, qdp_wo_query, qdp_wo_rotinv, qdp_a, "
                        "qdp_v_shape, qdp_v_order, qdp_v_tabletop; 'none': a row of its own); default: from the "
                        "default --name, else none")
    e.add_argument("--furniture", default="one_leg", choices=["one_leg", "square_table"])
    e.add_argument("--randomness", default="med", choices=["low", "med", "high"])
    e.add_argument("--rollouts", type=int, default=50, help="roll-outs per repetition (paper: 50)")
    e.add_argument("--repetitions", type=int, default=5, help="repetitions with their own seeds (paper: 5)")
    e.add_argument("--envs", type=int, default=10, help="environments stepped together per worker (paper: 10)")
    e.add_argument("--workers", type=int, default=2, help="worker processes (execution only: a resumed "
                                                          "evaluation may use another number)")
    add_ray_argument(e)
    e.add_argument("--seed", type=int, default=20_000, help="repetition s uses seeds seed + 1000 s + r")
    e.add_argument("--breakdown", default=None, choices=["shape", "order", "tabletop"])
    e.add_argument("--checkpoint-step", type=int, default=None, help="evaluate the EMA weights of checkpoint step N")
    e.add_argument("--encoder-step", type=int, default=None,
                   help="pair the decoders' checkpoint with this encoder checkpoint (default: the same step)")
    e.add_argument("--action-steps", type=int, default=None,
                   help="QDP: actions executed per chunk (default: the decoders' n_action_steps, 8)")
    e.add_argument("--inference-steps", type=int, default=None,
                   help="QDP: DDIM denoising steps per chunk (default: the decoders' inference_steps, 8); "
                        "fewer is faster")
    e.add_argument("--timestep-spacing", default=None, choices=["leading", "trailing", "linspace"],
                   help="QDP: where the DDIM steps lie (default: the decoders', leading); trailing starts "
                        "from the last training step, which few steps need")
    e.add_argument("--pose-refine", default="none", choices=["none", "icp", "icp-rig"],
                   help="QDP: icp fits the parts' meshes to the cloud from the encoder's estimates "
                        "(qdp.policies.qdp.refine), icp-rig with the options for camera clouds (--cloud rendered); "
                        "none (default) keeps the encoder's estimates: the paper's low level, which this protocol "
                        "measures (qdp eval-hierarchy defaults to icp, qdp demo to icp-rig)")
    add_cloud_argument(e, "synthetic")
    e.add_argument("--termination", default=None, choices=["learned", "privileged"],
                   help="BC and DP3: how a skill ends: learned (their progress head, default; the only one with "
                        "--cloud rendered) or privileged (the simulator's success predicate, an oracle QDP does "
                        "not get; the rows made before the learned one)")
    e.add_argument("--done-progress", type=float, default=None,
                   help="BC and DP3, learned termination: the predicted progress (0-1] that ends a skill (default 0.97)")
    e.add_argument("--jit", action="store_true",
                   help="QDP: sample with the decoders' U-Nets traced and frozen by TorchScript (faster on a CPU)")
    add_robot_argument(e)
    e.add_argument("--cloud-gripper", default=None, choices=ROBOT_NAMES,
                   help="whose gripper the synthetic clouds draw and the refinement removes (default: --robot's "
                        "own); --robot kinova_gen3 --cloud-gripper panda keeps the clouds a Panda-trained policy saw")
    hold = e.add_mutually_exclusive_group()
    hold.add_argument("--hold-until-at-hole", dest="hold_until_at_hole", action="store_true", default=True,
                      help="QDP: the insert decoder keeps the leg until the leg is estimated at the hole (default)")
    hold.add_argument("--release-anywhere", dest="hold_until_at_hole", action="store_false",
                      help="QDP: let the insert decoder open the gripper anywhere")
    e.add_argument("--videos", type=int, default=0, help="also record this many roll-outs as MP4")
    e.add_argument("--video-dir", default=None)
    e.add_argument("--out", default=None, help="results JSON (default results/eval/<name>_<furniture>_<randomness>.json)")
    e.add_argument("--quiet", action="store_true")
    e.set_defaults(func=_cmd_eval)
