"""BC: PointNet on the scene cloud + an MLP on the proprioception (and the skill's one-hot), fused
by an MLP that regresses the whole normalised action chunk; mean-squared error. The same PointNet
backbone as QDP's encoder, no query beyond the skill, no diffusion.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from qdp.models import Normalizer, PointNet
from qdp.policies.cloud_data import N_SKILLS, CloudChunkModel
from qdp.common.checks import Checker
from qdp.policies.qdp.config import check_chunk
from qdp.policies.qdp.states import EE_DIM
from qdp.training.config import TrainConfig

ACTION_DIM = 10


@dataclass
class BcConfig:
    n_points: int = 512
    table: bool = False
    pointnet_dims: tuple[int, ...] = (64, 128, 256)
    point_feat: int = 256
    state_dims: tuple[int, ...] = (64, 64)
    head_dims: tuple[int, ...] = (512, 512)
    dropout: float = 0.1
    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 8

    def __post_init__(self):
        with Checker(self) as c:
            c.integer("n_points", 1)
            c.flag("table")
            c.sizes("pointnet_dims")
            c.integer("point_feat", 1)
            c.sizes("state_dims", min_length=0)
            c.sizes("head_dims", min_length=0)
            c.number("dropout", 0.0, 1.0, hi_open=True)
            check_chunk(c)


BC_PRESETS = {
    "cpu": (BcConfig(), TrainConfig(steps=3000, batch_size=32, lr=1e-3, warmup_steps=200, threads=1)),
    "paper": (BcConfig(n_points=4096, pointnet_dims=(64, 128, 256, 512), point_feat=512, head_dims=(1024, 1024)),
              TrainConfig(steps=100_000, batch_size=256, lr=1e-4, warmup_steps=500, num_workers=8)),
    "tiny": (BcConfig(n_points=64, pointnet_dims=(16, 32), point_feat=32, state_dims=(16,), head_dims=(32,),
                      dropout=0.0),
             TrainConfig(steps=2, batch_size=4, val_every=2, checkpoint_every=2, log_every=1, warmup_steps=1)),
}


def _mlp(d: int, dims: tuple[int, ...], dropout: float = 0.0) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    for h in dims:
        layers += [nn.Linear(d, h), nn.ReLU()] + ([nn.Dropout(dropout)] if dropout else [])
        d = h
    return nn.Sequential(*layers), d


class BcNet(nn.Module):
    """``points (B, N, 3)``, ``agent (B, n_obs, 10 + n_skills)`` (normalised) -> ``(B, horizon, 10)``."""

    def __init__(self, cfg: BcConfig):
        super().__init__()
        self.cfg = cfg
        self.pointnet = PointNet(3, cfg.pointnet_dims, cfg.point_feat, norm="layer")
        self.state, ds = _mlp(cfg.n_obs_steps * (EE_DIM + N_SKILLS), cfg.state_dims)
        self.head, dh = _mlp(cfg.point_feat + ds, cfg.head_dims, cfg.dropout)
        self.out = nn.Linear(dh, cfg.horizon * ACTION_DIM)

    def forward(self, points: torch.Tensor, agent: torch.Tensor) -> torch.Tensor:
        z = torch.cat([self.pointnet(points), self.state(agent.flatten(1))], dim=-1)
        return self.out(self.head(z)).view(-1, self.cfg.horizon, ACTION_DIM)


class BcModel(CloudChunkModel):
    kind = "bc"
    config_cls = BcConfig

    def __init__(self, cfg: BcConfig, normalizers: dict[str, Normalizer]):
        super().__init__(cfg, normalizers)
        self.net = BcNet(cfg)

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        pred = self.net(*self.normalized_inputs(batch["points"], batch["agent"]))
        loss = F.mse_loss(pred, self.normalizers["action"].normalize(batch["action"]))
        return loss, {"loss": loss.item()}

    @torch.no_grad()
    def predict(self, points: torch.Tensor, agent: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Raw action chunk ``(B, horizon, 10)``."""
        return self.normalizers["action"].unnormalize(self.net(*self.normalized_inputs(points, agent)))
