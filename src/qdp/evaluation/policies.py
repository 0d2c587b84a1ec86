"""The one policy factory: a policy kind and a model folder in, a policy for ``n`` environments out.

``qdp eval`` (:func:`qdp.evaluation.harness.evaluate`), the hierarchy
(:func:`qdp.agent.hierarchy.build_low_level`), ``qdp demo`` and on-policy collection all build
their policies here, so a folder is resolved, checked and loaded the same way everywhere, and
:func:`model_folders` names exactly the folders whose weights a run uses (their checksums go into
the run's provenance, :mod:`qdp.evaluation.provenance`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from qdp.assembly.skills import Skill
import qdp
from qdp.evaluation.deployable import check_cloud, cloud_source
from qdp.expert.policy import ExpertPolicy
from qdp.policies.chunk_policy import ChunkPolicy, check_termination
from qdp.policies.qdp.refine import refine_config
from qdp.policies.qdp.runtime import QdpPolicy, TerminalConfig
from qdp.policies.registry import load_model

POLICY_KINDS = ("expert", "qdp", "qdp-a", "bc", "dp3")


@dataclass(frozen=True)
class PolicyChoice:
    """Which policy, from which weights, with which inference options.

    Attributes:
        kind: ``expert`` (the scripted FSM), ``qdp`` (encoder + decoders), ``qdp-a`` (decoders on
            the simulator's true states), ``bc`` or ``dp3``.
        checkpoints: folder with ``encoder/`` and ``decoder_<skill>/`` (QDP), or ``bc/`` / ``dp3/``
            (a ``qdp train`` run folder or a shipped ``checkpoints/...`` folder); None for the expert.
        encoder_dir: take ``encoder/`` from this folder instead (the w/o query ablation).
        checkpoint_step, encoder_step: load ``checkpoints/step_N`` (EMA weights) instead of the
            exported model (the encoder's step defaults to the decoders').
        pose_refine: QDP: a :func:`~qdp.policies.qdp.refine.refine_config` name (``"icp"``) or None.
        action_steps, inference_steps, timestep_spacing, jit: QDP sampling options (None: the
            decoders' own).
        hold_until_at_hole: QDP's insert terminal rule (None: the runtime's default).
        seed: the policy's own noise seed; device: torch device.
        cloud: where the cloud comes from (:mod:`qdp.evaluation.deployable`): ``synthetic``
            (composed from the true part poses, the paper's protocol) or ``rendered`` (the rig
            pipeline on the depth cameras' frames of a rig observation; QDP, BC and DP3 only —
            the expert and QDP-A read the simulator's true state by design).
        termination: BC and DP3: ``learned`` (their progress head; None means it) or ``privileged``
            (the simulator's success predicate; refused on the rendered cloud).
        done_progress: BC and DP3, learned termination: the progress that ends a skill (None: 0.97).
        robot: the simulated arm (the expert's pad reach and wrist range come from it).
        cloud_gripper: whose gripper the synthetic clouds draw and the refinement removes (None:
            ``robot``'s own).
    """

    kind: str
    checkpoints: str | None = None
    encoder_dir: str | None = None
    checkpoint_step: int | None = None
    encoder_step: int | None = None
    pose_refine: str | None = None
    action_steps: int | None = None
    inference_steps: int | None = None
    timestep_spacing: str | None = None
    hold_until_at_hole: bool | None = None
    jit: bool = False
    seed: int = 0
    device: str = "cpu"
    cloud: str = "synthetic"
    termination: str | None = None
    done_progress: float | None = None
    robot: str = "panda"
    cloud_gripper: str | None = None

    @property
    def gripper(self) -> str:
        """The robot whose hand the clouds show."""
        return self.cloud_gripper or self.robot

    def __post_init__(self):
        check_cloud(self.cloud)
        if self.termination is not None:
            check_termination(self.termination)
            if self.kind not in ("bc", "dp3"):
                raise ValueError(f"termination chooses how BC and DP3 end a skill, not {self.kind}")
            if self.termination == "privileged" and self.cloud == "rendered":
                raise ValueError("termination 'privileged' reads the simulator's success predicate, which the "
                                 "rendered (deployable) path must not; use 'learned'")
        if self.cloud == "rendered" and self.kind in ("expert", "qdp-a"):
            raise ValueError(f"policy {self.kind!r} reads the simulator's true state, which a rig does not have: "
                             "the rendered (deployable) cloud serves qdp, bc and dp3; use --cloud synthetic")
        if self.kind not in POLICY_KINDS:
            raise ValueError(f"unknown low level {self.kind!r}; choose one of {list(POLICY_KINDS)}")
        if self.kind != "expert" and not self.checkpoints:
            raise ValueError(f"policy {self.kind!r} needs a checkpoint folder (--checkpoints / --policy-dir: a "
                             f"folder written by qdp train, or the shipped checkpoints/ folder)")
        if self.pose_refine is not None and self.kind != "qdp":
            raise ValueError(f"pose_refine refines the encoder's estimates: only for policy qdp, not {self.kind}")


def resolve_checkpoints(path) -> Path:
    """``path`` as given, or, when it is relative and absent, under the source checkout (so
    ``checkpoints/...`` works from any working directory of an editable install)."""
    p = Path(path)
    if p.exists() or p.is_absolute():
        return p
    repo = Path(qdp.__file__).resolve().parents[2]
    return repo / p if (repo / p).exists() else p


def _model_dir(choice: PolicyChoice, name: str) -> Path:
    base = choice.encoder_dir if name == "encoder" and choice.encoder_dir else choice.checkpoints
    root = resolve_checkpoints(base)
    if not root.is_dir():
        raise FileNotFoundError(f"checkpoint folder {root} does not exist; train with `qdp train` or use the "
                                f"shipped checkpoints/ folder")
    path = root / name
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: the checkpoint folder needs it (train it with `qdp train`)")
    step = choice.checkpoint_step
    if name == "encoder" and choice.encoder_step is not None:
        step = choice.encoder_step
    if step is None:
        return path
    ck = path / "checkpoints" / f"step_{step:07d}"
    if not ck.exists():
        have = sorted(p.name for p in (path / "checkpoints").glob("step_*"))
        raise FileNotFoundError(f"{ck} does not exist; checkpoints there: {have}")
    return ck


def baseline_model_names(root: Path, kind: str) -> list[str]:
    """The model folders of a BC or DP3 policy in ``root``: ``<kind>/`` (one model for every
    skill) and any ``<kind>_<skill>/`` (a model for that skill, used instead of the shared one);
    without ``<kind>/`` all four skills need their own."""
    per_skill = [f"{kind}_{s.name.lower()}" for s in Skill if (root / f"{kind}_{s.name.lower()}").is_dir()]
    if (root / kind).exists() or len(per_skill) < len(Skill):
        return [kind] + per_skill  # a missing shared model is reported by _model_dir
    return per_skill


def model_folders(choice: PolicyChoice) -> dict[str, Path]:
    """``{model name: folder}`` of every model ``choice`` loads (empty for the expert); raises
    ``FileNotFoundError`` saying what to do when one is missing."""
    if choice.kind == "expert":
        return {}
    if choice.kind in ("bc", "dp3"):
        names = baseline_model_names(resolve_checkpoints(choice.checkpoints), choice.kind)
    else:
        names = [f"decoder_{s.name.lower()}" for s in Skill] + ([] if choice.kind == "qdp-a" else ["encoder"])
    return {n: _model_dir(choice, n) for n in names}


def policy_factory(choice: PolicyChoice, spec, shape_variant: str | None = None) -> Callable[[int], object]:
    """Load ``choice``'s models once; return ``make(n)`` giving a policy serving ``n``
    environments (QDP, BC and DP3 batch them; the expert is one instance per call).
    ``shape_variant``: the cloud shows that variant of the legs (the shape breakdown)."""
    if choice.kind == "expert":
        return lambda n: ExpertPolicy(spec, seed=choice.seed, robot=choice.robot)

    dirs = model_folders(choice)
    dev = choice.device
    if choice.kind in ("bc", "dp3"):
        loaded = {name: load_model(path, choice.kind, device=dev) for name, path in dirs.items()}
        models = {s: loaded.get(f"{choice.kind}_{s.name.lower()}") or loaded[choice.kind] for s in Skill}
        cfg = next(iter(loaded.values())).cfg

        def make_chunk(n):
            cs = cloud_source(choice.cloud, spec, cfg.n_points, cfg.table, shape_variant, choice.seed, choice.gripper)
            return ChunkPolicy(spec, models, cs, seed=choice.seed, n_envs=n, device=dev,
                               termination=choice.termination or "learned",
                               **({} if choice.done_progress is None else {"done_progress": choice.done_progress}))

        return make_chunk

    decs = {s: load_model(dirs[f"decoder_{s.name.lower()}"], "qdp-decoder", device=dev) for s in Skill}
    enc = load_model(dirs["encoder"], "qdp-encoder", device=dev) if "encoder" in dirs else None
    refine = refine_config(choice.pose_refine)
    terminal = TerminalConfig() if choice.hold_until_at_hole is None else \
        TerminalConfig(hold_until_at_hole=choice.hold_until_at_hole)

    def make_qdp(n):
        cs = None
        if enc is not None:
            cs = cloud_source(choice.cloud, spec, enc.cfg.n_points, enc.cfg.table, shape_variant, choice.seed,
                              choice.gripper)
        return QdpPolicy(spec, decs, enc, cloud_source=cs, terminal=terminal, seed=choice.seed, n_envs=n, device=dev,
                         robot=choice.gripper,
                         action_steps=choice.action_steps, inference_steps=choice.inference_steps,
                         timestep_spacing=choice.timestep_spacing, refine=refine, jit=bool(choice.jit))

    return make_qdp


def build_policy(choice: PolicyChoice, spec, n: int = 1):
    """One policy for ``n`` environments (:func:`policy_factory` called once)."""
    return policy_factory(choice, spec)(n)


__all__ = ["POLICY_KINDS", "PolicyChoice", "baseline_model_names", "build_policy", "model_folders", "policy_factory", "resolve_checkpoints"]
