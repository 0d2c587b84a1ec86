"""BC: a PointNet on the scene cloud + an MLP on the proprioception (and the skill's one-hot), fused
by an MLP that regresses the whole normalised action chunk; mean-squared error. No query beyond
the skill, no diffusion. The ``cpu`` preset uses DP3's point encoder (per-point MLP 64-128-256 with
LayerNorm, max-pool, projection to 64) and DP3's chunking (horizon 4, 2 observed, 3 executed).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from qdp.models import Normalizer, PointNet
from qdp.policies.cloud_data import N_SKILLS, CloudChunkModel, check_baseline_options, relative_actions
from qdp.common.checks import Checker
from qdp.policies.qdp.config import check_chunk
from qdp.policies.qdp.states import EE_DIM
from qdp.training.config import TrainConfig

ACTION_DIM = 10


@dataclass
class BcConfig:
    """BC's model. pointnet_dims / point_feat: the point encoder; state_dims: the proprioception
    MLP; head_dims / dropout: the regression head; horizon / n_obs_steps / n_action_steps: the chunk.
    progress_weight, relative, held_offset_*: :func:`qdp.policies.cloud_data.check_baseline_options`.
    """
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
    progress_weight: float = 0.1
    relative: bool = False
    held_offset_std: tuple[float, float] = (0.0, 0.0)
    held_offset_max: float = 0.012
    held_offset_prob: float = 0.5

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
            check_baseline_options(c)


BC_PRESETS = {
    # DP3's point encoder (projection to 64) and chunking, an MLP head regressing the chunk
    "cpu": (BcConfig(point_feat=64, horizon=4, n_obs_steps=2, n_action_steps=3, relative=True),
            TrainConfig(steps=8000, batch_size=64, lr=1e-3, warmup_steps=500, threads=1, checkpoint_every=2000)),
    "paper": (BcConfig(n_points=1024, point_feat=64, head_dims=(1024, 1024), horizon=4, n_obs_steps=2, n_action_steps=3,
                       relative=True),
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
        self.feat_dim = cfg.point_feat + ds

    def features(self, points: torch.Tensor, agent: torch.Tensor) -> torch.Tensor:
        """``(B, point_feat + state width)`` observation features."""
        return torch.cat([self.pointnet(points), self.state(agent.flatten(1))], dim=-1)

    def forward(self, points: torch.Tensor, agent: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        z = self.features(points, agent) if z is None else z
        return self.out(self.head(z)).view(-1, self.cfg.horizon, ACTION_DIM)


class BcModel(CloudChunkModel):
    kind = "bc"
    config_cls = BcConfig

    def __init__(self, cfg: BcConfig, normalizers: dict[str, Normalizer]):
        super().__init__(cfg, normalizers)
        self.net = BcNet(cfg)
        self._build_progress_head(self.net.feat_dim)

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        z = self.net.features(*self.normalized_inputs(batch["points"], batch["agent"]))
        action_loss = F.mse_loss(self.net(None, None, z), self.normalizers["action"].normalize(batch["action"]))
        progress_loss = self.progress_loss(z, batch)
        loss = action_loss + self.cfg.progress_weight * progress_loss
        return loss, {"loss": loss.item(), "action_loss": action_loss.item(), "progress_loss": progress_loss.item()}

    @torch.no_grad()
    def predict(self, points: torch.Tensor, agent: torch.Tensor, generator: torch.Generator | None = None,
                with_progress: bool = False):
        """Raw action chunk ``(B, horizon, 10)``; with ``with_progress`` also the progress ``(B,)``."""
        z = self.net.features(*self.normalized_inputs(points, agent))
        chunk = self.normalizers["action"].unnormalize(self.net(None, None, z))
        if self.cfg.relative:
            chunk = relative_actions(chunk, agent, +1.0)
        return (chunk, self.progress_from_features(z)) if with_progress else chunk
