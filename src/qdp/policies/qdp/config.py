"""Typed configurations of QDP's low level, with named presets.

``cpu``: with the encoder's local refinement stage (``--no-refine`` gives the paper's encoder),
sized so the encoder and all four decoders train in well under two hours on 2 cores and
one action chunk (encoder + DDIM decoder) takes about 25 ms at batch 1 on a laptop CPU.
``paper``: the sizes of the paper and Diffusion Policy (4096 points, U-Net (256, 512, 1024)),
for a GPU.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, is_dataclass
from typing import Any

from qdp.common.checks import Checker
from qdp.models.diffusion import SPACINGS
from qdp.policies.qdp.states import ROT_DIMS
from qdp.training.config import TrainConfig
from qdp.assembly.skills import Skill

POOLS = ("max", "maxmean")
"""PointNet pooling of the encoder (:class:`qdp.models.PointNet`)."""
FRAMES = ("world", "ee")
"""Frames the encoder regresses in."""
ROTATIONS = tuple(ROT_DIMS)
"""Rotation forms of the queried part (:mod:`qdp.policies.qdp.states`)."""


def check_chunk(c: Checker) -> None:
    """``horizon``, ``n_obs_steps``, ``n_action_steps`` of an action-chunk config: the executed
    actions start at the last observed step and stay inside the chunk."""
    cfg = c.cfg
    if c.integer("horizon", 1) and c.integer("n_obs_steps", 1, cfg.horizon):
        c.integer("n_action_steps", 1, cfg.horizon - cfg.n_obs_steps + 1)


def check_unet(c: Checker) -> None:
    """``down_dims``, ``step_embed_dim``, ``kernel_size``, ``n_groups`` of a
    :class:`~qdp.models.ConditionalUnet1D` over chunks of ``horizon`` steps."""
    cfg = c.cfg
    if c.sizes("down_dims") and c.ok("horizon"):
        levels = 2 ** (len(cfg.down_dims) - 1)
        c.require("horizon", cfg.horizon % levels == 0,
                  f"{cfg.horizon} must be divisible by {levels} = 2 ** (len(down_dims) - 1) (the U-Net halves it at "
                  f"every level but the last)")
    if c.integer("step_embed_dim", 4):
        c.require("step_embed_dim", cfg.step_embed_dim % 2 == 0,
                  f"must be even (sinusoidal features come in sin/cos pairs), got {cfg.step_embed_dim}")
    if c.integer("kernel_size", 1):
        c.require("kernel_size", cfg.kernel_size % 2 == 1,
                  f"must be odd (length-preserving convolutions), got {cfg.kernel_size}")
    if c.integer("n_groups", 1) and c.ok("down_dims"):
        c.require("n_groups", all(d % cfg.n_groups == 0 for d in cfg.down_dims),
                  f"{cfg.n_groups} must divide every width in down_dims {tuple(cfg.down_dims)} (GroupNorm)")


@dataclass
class EncoderConfig:
    """Query-centric encoder (the paper's Section IV-B, equation 2).

    n_points: points per cloud. table: include the work-table surface in the cloud (off, as in
    the paper: parts and gripper only; real-rig clouds remove the ground plane). pointnet_dims: per-point layer widths; point_feat: projected
    cloud feature; pool: ``max`` (PointNet) or ``maxmean`` (:class:`qdp.models.PointNet`). embed_dim: size of each of the skill / part / contact embeddings. ee_dim:
    width of the end-effector layer. fusion_dims, dropout: the fusion MLP. rotation: ``rotinv``
    (two angles, :mod:`qdp.policies.qdp.states`) or ``quat`` (the w/o rot-inv ablation).
    alpha, beta, gamma: weights of the part-position, part-rotation and contact-position terms
    (on normalised targets). query: the query-centric structure; ``False`` is the w/o query
    ablation (no query embeddings: the states of all parts and contacts are estimated jointly
    and the queried part's and contact's slots are read out). frame: ``world`` (the paper) or
    ``ee`` (cloud and positions relative to the end-effector position). refine: a second,
    local stage (:class:`qdp.policies.qdp.encoder.Refiner`): the ``refine_points`` points
    nearest each coarse estimate, centred on it and scaled by ``refine_scale`` (m), go through a
    small PointNet that regresses the correction; while training the crop centre is jittered by
    ``refine_center_noise`` (m) so the stage learns to correct realistic first-stage errors.
    """

    n_points: int = 1024
    table: bool = False
    pointnet_dims: tuple[int, ...] = (64, 128, 256)
    point_feat: int = 256
    pool: str = "max"
    embed_dim: int = 32
    ee_dim: int = 64
    fusion_dims: tuple[int, ...] = (256, 256)
    dropout: float = 0.1
    rotation: str = "rotinv"
    query: bool = True
    frame: str = "world"
    refine: bool = False
    refine_points: int = 128
    refine_dims: tuple[int, ...] = (64, 128)
    refine_feat: int = 128
    refine_scale: float = 0.05
    refine_center_noise: float = 0.005
    alpha: float = 1.0
    beta: float = 0.5
    gamma: float = 1.0
    screw_cap: int = 50

    def __post_init__(self):
        with Checker(self) as c:
            c.integer("n_points", 1)
            c.flag("table", "query", "refine")
            c.sizes("pointnet_dims")
            c.integer("point_feat", 1)
            c.one_of("pool", POOLS)
            c.integer("embed_dim", 1)
            c.integer("ee_dim", 1)
            c.sizes("fusion_dims", min_length=0)
            c.number("dropout", 0.0, 1.0, hi_open=True)
            c.one_of("rotation", ROTATIONS)
            c.one_of("frame", FRAMES)
            c.integer("refine_points", 1)
            c.sizes("refine_dims")
            c.integer("refine_feat", 1)
            c.number("refine_scale", 0.0, lo_open=True)
            c.number("refine_center_noise", 0.0)
            if c.number("alpha", 0.0) & c.number("beta", 0.0) & c.number("gamma", 0.0):
                c.require("alpha", self.alpha + self.beta + self.gamma > 0,
                          "(and beta, gamma) are all 0: the loss would be 0")
            c.integer("screw_cap", 1, optional=True)


@dataclass
class DecoderConfig:
    """Per-skill diffusion action decoder (equations 3 and 4).

    horizon / n_obs_steps / n_action_steps: Diffusion Policy's 16 / 2 / 8 (the robot executes
    8 actions per chunk). down_dims, step_embed_dim, kernel_size, n_groups: the U-Net.
    train_steps: DDPM steps (100, ``squaredcos_cap_v2``, epsilon prediction, clipped samples);
    inference_steps: DDIM steps at run time; timestep_spacing where they lie (``leading``, Diffusion
    Policy's; ``trailing`` starts from the last training step: :func:`qdp.models.diffusion.make_schedulers`).
    cond_noise_pos (m) / cond_noise_rot (rad): Gaussian
    noise added to the true conditioning states while training, so the decoder tolerates the
    encoder's estimation errors at run time (0 reproduces the paper; more than a fraction of the
    1.5 mm insertion clearance teaches the decoder to ignore the offsets insertion needs).
    relative: add ``P_j - P_i`` and ``P_i - p_e`` to the condition and predict action positions
    relative to the end-effector (:func:`qdp.policies.qdp.decoder.features`; False = the paper).
    held_offset_std (m, xy and z) / held_offset_max (m) / held_offset_prob: in-hand offset
    augmentation (ours; 0 = off, the paper). For a training window whose gripper command stays
    closed over the whole chunk, the held part is moved by a random offset d in the hand
    (``P_i + d`` in both observed steps) and the chunk's end-effector positions by ``-d``, which
    is what brings a rigidly held part along the demonstrated path. The scripted grasp holds a
    leg within about 1.4 mm of the same place; the learned grasp does not, and inserts that start
    with the leg several millimetres off in the hand fail. Meant for insert.
    """

    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 8
    down_dims: tuple[int, ...] = (64, 128, 256)
    step_embed_dim: int = 64
    kernel_size: int = 5
    n_groups: int = 8
    train_steps: int = 100
    inference_steps: int = 8
    timestep_spacing: str = "leading"
    rotation: str = "rotinv"
    relative: bool = True
    cond_noise_pos: float = 0.0005
    cond_noise_rot: float = 0.01
    screw_cap: int | None = None
    held_offset_std: tuple[float, float] = (0.0, 0.0)
    held_offset_max: float = 0.012
    held_offset_prob: float = 0.5

    def __post_init__(self):
        with Checker(self) as c:
            check_chunk(c)
            check_unet(c)
            if c.integer("train_steps", 1):
                c.integer("inference_steps", 1, self.train_steps)
            c.one_of("timestep_spacing", SPACINGS)
            c.one_of("rotation", ROTATIONS)
            c.flag("relative")
            c.number("cond_noise_pos", 0.0)
            c.number("cond_noise_rot", 0.0)
            c.integer("screw_cap", 1, optional=True)
            c.numbers("held_offset_std", length=2, lo=0.0)
            c.number("held_offset_max", 0.0)
            c.number("held_offset_prob", 0.0, 1.0)


@dataclass
class Preset:
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    encoder_train: TrainConfig = field(default_factory=TrainConfig)
    decoder_train: TrainConfig = field(default_factory=TrainConfig)
    decoder_steps: dict = field(default_factory=dict)
    """Per-skill optimiser steps overriding ``decoder_train.steps`` (the precision skills)."""
    decoder_skill: dict = field(default_factory=dict)
    """Per-skill ``DecoderConfig`` fields overriding ``decoder`` (``{"insert": {...}}``)."""

    def __post_init__(self):
        skills = [s.name.lower() for s in Skill]
        known = {f.name for f in fields(DecoderConfig)}
        with Checker(self) as c:
            for name in ("decoder_steps", "decoder_skill"):
                bad = sorted(set(getattr(self, name)) - set(skills))
                c.require(name, not bad, f"has unknown skills {bad}; choose among {skills}")
            for sk, n in self.decoder_steps.items():
                c.require("decoder_steps", isinstance(n, int) and not isinstance(n, bool) and n >= 1,
                          f"{sk!r}: must be an integer >= 1, got {n!r}")
            for sk, kw in self.decoder_skill.items():
                bad = sorted(set(kw) - known)
                c.require("decoder_skill", not bad, f"{sk!r}: DecoderConfig has no fields {bad}")
        for sk in self.decoder_skill:
            self.decoder_for(sk)  # the overridden DecoderConfig checks its own fields

    def decoder_for(self, skill: str) -> DecoderConfig:
        from dataclasses import replace

        return replace(self.decoder, **self.decoder_skill.get(skill, {}))

    def decoder_train_for(self, skill: str) -> TrainConfig:
        from dataclasses import replace

        steps = self.decoder_steps.get(skill)
        return replace(self.decoder_train, steps=steps) if steps else self.decoder_train


PRESETS: dict[str, Preset] = {
    "cpu": Preset(
        encoder=EncoderConfig(refine=True),
        decoder=DecoderConfig(),
        encoder_train=TrainConfig(steps=4000, batch_size=32, lr=1e-3, warmup_steps=200, threads=1),
        decoder_train=TrainConfig(steps=3000, batch_size=64, lr=1e-3, warmup_steps=200, threads=1),
        decoder_steps={"grasp": 8000, "insert": 8000, "screw": 8000},
        decoder_skill={"insert": {"held_offset_std": (0.004, 0.003)}},
    ),
    "paper": Preset(
        encoder=EncoderConfig(n_points=4096, pointnet_dims=(64, 128, 256, 512), point_feat=512, embed_dim=64,
                              ee_dim=128, fusion_dims=(512, 256), dropout=0.1),
        decoder=DecoderConfig(down_dims=(256, 512, 1024), step_embed_dim=256, inference_steps=10),
        encoder_train=TrainConfig(steps=100_000, batch_size=256, lr=1e-4, warmup_steps=500, num_workers=8,
                                  val_every=5000, checkpoint_every=10_000),
        decoder_train=TrainConfig(steps=100_000, batch_size=256, lr=1e-4, warmup_steps=500,
                                  val_every=5000, checkpoint_every=10_000),
    ),
    "tiny": Preset(
        encoder=EncoderConfig(n_points=128, pointnet_dims=(16, 32), point_feat=32, embed_dim=8, ee_dim=16,
                              fusion_dims=(32,), dropout=0.0),
        decoder=DecoderConfig(down_dims=(16, 32), step_embed_dim=16, n_groups=4, inference_steps=4),
        encoder_train=TrainConfig(steps=2, batch_size=4, val_every=2, checkpoint_every=2, log_every=1, warmup_steps=1),
        decoder_train=TrainConfig(steps=2, batch_size=4, val_every=2, checkpoint_every=2, log_every=1, warmup_steps=1),
    ),
}
"""Named presets; ``tiny`` exists for tests and smoke runs."""


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None


def to_dict(cfg: Any) -> dict:
    return asdict(cfg)


def from_dict(cls, d: dict):
    """Build dataclass ``cls`` from a dict, refusing unknown keys (a config of another version)."""
    if not isinstance(d, dict):
        raise ValueError(f"{cls.__name__}: expected a mapping, got {type(d).__name__}")
    names = {f.name: f for f in fields(cls)}
    unknown = set(d) - set(names)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown keys {sorted(unknown)} (a config of another qdp version?)")
    kw = {}
    for k, v in d.items():
        if is_dataclass(names[k].type):
            v = from_dict(names[k].type, v)
        elif isinstance(v, list):
            v = tuple(v)
        kw[k] = v
    return cls(**kw)


def override(cfg, **kw):
    """A copy of dataclass ``cfg`` with the given fields replaced (``None`` values ignored)."""
    from dataclasses import replace

    names = {f.name for f in fields(cfg)}
    bad = set(kw) - names
    if bad:
        raise ValueError(f"{type(cfg).__name__} has no fields {sorted(bad)}")
    return replace(cfg, **{k: v for k, v in kw.items() if v is not None})
