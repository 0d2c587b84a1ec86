"""DP3 (Ze et al., 2024): a compact point encoder — per-point MLP (64, 128, 256) with LayerNorm,
max-pool, projection to 64 — and a state MLP (64, 64) whose features condition a FiLM U-Net
diffusion decoder over action chunks. XYZ only; ``prediction_type="sample"``; DDPM 100 training
steps, DDIM at inference (10 steps); the ``cpu`` preset takes DP3's chunking (horizon 4, 2 observed
steps, 3 executed) with the U-Net at the width of QDP's ``cpu`` decoders. Here the cloud is that of the last observed step and the state
includes the skill's one-hot (the hierarchy tells the baseline which skill it is executing).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from qdp.models import ConditionalUnet1D, Normalizer, PointNet
from qdp.models.diffusion import ddim_sample_unet, make_schedulers
from qdp.policies.cloud_data import N_SKILLS, CloudChunkModel, check_baseline_options, relative_actions
from qdp.common.checks import Checker
from qdp.policies.qdp.config import check_chunk, check_unet
from qdp.policies.qdp.states import EE_DIM
from qdp.training.config import TrainConfig

ACTION_DIM = 10


@dataclass
class Dp3Config:
    """DP3's model. encoder_dims / point_feat: the point encoder; state_dims: the proprioception MLP;
    down_dims / step_embed_dim / kernel_size / n_groups: the U-Net; train_steps / inference_steps:
    DDPM and DDIM steps; horizon / n_obs_steps / n_action_steps: the chunk.
    progress_weight, relative, held_offset_*: :func:`qdp.policies.cloud_data.check_baseline_options`.
    """
    n_points: int = 512
    table: bool = False
    encoder_dims: tuple[int, ...] = (64, 128, 256)
    point_feat: int = 64
    state_dims: tuple[int, ...] = (64, 64)
    down_dims: tuple[int, ...] = (64, 128, 256)
    step_embed_dim: int = 64
    kernel_size: int = 5
    n_groups: int = 8
    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 8
    train_steps: int = 100
    inference_steps: int = 10
    progress_weight: float = 0.1
    relative: bool = False
    held_offset_std: tuple[float, float] = (0.0, 0.0)
    held_offset_max: float = 0.012
    held_offset_prob: float = 0.5

    def __post_init__(self):
        with Checker(self) as c:
            c.integer("n_points", 1)
            c.flag("table")
            c.sizes("encoder_dims")
            c.integer("point_feat", 1)
            c.sizes("state_dims")
            check_chunk(c)
            check_unet(c)
            if c.integer("train_steps", 1):
                c.integer("inference_steps", 1, self.train_steps)
            check_baseline_options(c)


DP3_PRESETS = {
    # DP3's own chunking (horizon 4, 2 observed steps, 3 executed), its encoder and 512 points, the
    # U-Net at the width of QDP's cpu decoders; positions relative to the hand as QDP's decoders
    "cpu": (Dp3Config(horizon=4, n_obs_steps=2, n_action_steps=3, relative=True),
            TrainConfig(steps=8000, batch_size=64, lr=1e-3, warmup_steps=500, threads=1, checkpoint_every=2000)),
    "paper": (Dp3Config(n_points=1024, down_dims=(512, 1024, 2048), step_embed_dim=128, horizon=4, n_obs_steps=2,
                        n_action_steps=3, relative=True),
              TrainConfig(steps=100_000, batch_size=256, lr=1e-4, warmup_steps=500, num_workers=8)),
    "tiny": (Dp3Config(n_points=64, encoder_dims=(16, 32), point_feat=16, state_dims=(16,), down_dims=(16, 32),
                       step_embed_dim=16, n_groups=4, inference_steps=4),
             TrainConfig(steps=2, batch_size=4, val_every=2, checkpoint_every=2, log_every=1, warmup_steps=1)),
}


class Dp3Model(CloudChunkModel):
    kind = "dp3"
    config_cls = Dp3Config

    def __init__(self, cfg: Dp3Config, normalizers: dict[str, Normalizer]):
        super().__init__(cfg, normalizers)
        self.net = nn.ModuleDict({
            "points": PointNet(3, cfg.encoder_dims, cfg.point_feat, norm="layer"),
            "state": nn.Sequential(*[m for a, b in zip((cfg.n_obs_steps * (EE_DIM + N_SKILLS),) + cfg.state_dims[:-1],
                                                        cfg.state_dims) for m in (nn.Linear(a, b), nn.ReLU())]),
        })
        self.net["unet"] = ConditionalUnet1D(ACTION_DIM, cfg.point_feat + cfg.state_dims[-1], cfg.step_embed_dim,
                                             tuple(cfg.down_dims), cfg.kernel_size, cfg.n_groups)
        self.train_scheduler, self.sample_scheduler = make_schedulers(cfg.train_steps, "sample")
        self._build_progress_head(cfg.point_feat + cfg.state_dims[-1])

    def _cond(self, points: torch.Tensor, agent: torch.Tensor) -> torch.Tensor:
        pts, ag = self.normalized_inputs(points, agent)
        return torch.cat([self.net["points"](pts), self.net["state"](ag.flatten(1))], dim=-1)

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        cond = self._cond(batch["points"], batch["agent"])
        x0 = self.normalizers["action"].normalize(batch["action"])
        noise = torch.randn_like(x0)
        k = torch.randint(0, self.cfg.train_steps, (x0.shape[0],), device=x0.device)
        pred = self.net["unet"](self.train_scheduler.add_noise(x0, noise, k), k, cond)
        action_loss = F.mse_loss(pred, x0)
        progress_loss = self.progress_loss(cond, batch)
        loss = action_loss + self.cfg.progress_weight * progress_loss
        return loss, {"loss": loss.item(), "action_loss": action_loss.item(), "progress_loss": progress_loss.item()}

    @torch.no_grad()
    def predict(self, points: torch.Tensor, agent: torch.Tensor, generator: torch.Generator | None = None,
                with_progress: bool = False):
        """Raw action chunk ``(B, horizon, 10)``; with ``with_progress`` also the progress ``(B,)``."""
        cond = self._cond(points, agent)
        x = ddim_sample_unet(self.net["unet"], cond, (points.shape[0], self.cfg.horizon, ACTION_DIM),
                             self.sample_scheduler, self.cfg.inference_steps, cond, generator)
        chunk = self.normalizers["action"].unnormalize(x)
        if self.cfg.relative:
            chunk = relative_actions(chunk, agent, +1.0)
        return (chunk, self.progress_from_features(cond)) if with_progress else chunk
