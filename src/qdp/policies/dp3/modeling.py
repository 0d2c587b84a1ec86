"""DP3 (Ze et al., 2024): a compact point encoder — per-point MLP (64, 128, 256) with LayerNorm,
max-pool, projection to 64 — and a state MLP (64, 64) whose features condition a FiLM U-Net
diffusion decoder over action chunks. XYZ only; ``prediction_type="sample"``; DDPM 100 training
steps, DDIM at inference (10 steps). Here the cloud is that of the last observed step and the state
includes the skill's one-hot (the hierarchy tells the baseline which skill it is executing).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from qdp.models import ConditionalUnet1D, Normalizer, PointNet
from qdp.models.diffusion import ddim_sample_unet, make_schedulers
from qdp.policies.cloud_data import N_SKILLS, CloudChunkModel
from qdp.common.checks import Checker
from qdp.policies.qdp.config import check_chunk, check_unet
from qdp.policies.qdp.states import EE_DIM
from qdp.training.config import TrainConfig

ACTION_DIM = 10


@dataclass
class Dp3Config:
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


DP3_PRESETS = {
    "cpu": (Dp3Config(), TrainConfig(steps=3000, batch_size=32, lr=1e-3, warmup_steps=200, threads=1)),
    "paper": (Dp3Config(n_points=1024, down_dims=(512, 1024, 2048), step_embed_dim=128),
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

    def _cond(self, points: torch.Tensor, agent: torch.Tensor) -> torch.Tensor:
        pts, ag = self.normalized_inputs(points, agent)
        return torch.cat([self.net["points"](pts), self.net["state"](ag.flatten(1))], dim=-1)

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        cond = self._cond(batch["points"], batch["agent"])
        x0 = self.normalizers["action"].normalize(batch["action"])
        noise = torch.randn_like(x0)
        k = torch.randint(0, self.cfg.train_steps, (x0.shape[0],), device=x0.device)
        pred = self.net["unet"](self.train_scheduler.add_noise(x0, noise, k), k, cond)
        loss = F.mse_loss(pred, x0)
        return loss, {"loss": loss.item()}

    @torch.no_grad()
    def predict(self, points: torch.Tensor, agent: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        cond = self._cond(points, agent)
        x = ddim_sample_unet(self.net["unet"], cond, (points.shape[0], self.cfg.horizon, ACTION_DIM),
                             self.sample_scheduler, self.cfg.inference_steps, cond, generator)
        return self.normalizers["action"].unnormalize(x)
