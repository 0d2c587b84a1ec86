"""DP3 (Ze et al., 2024): a compact point encoder — per-point MLP (64, 128, 256) with LayerNorm,
max-pool, projection to 64 — and a state MLP (64, 64) whose features condition a FiLM U-Net
diffusion decoder over action chunks. XYZ only; ``prediction_type="sample"``; DDPM 100 training
steps, DDIM at inference (10 steps). Here the cloud is that of the last observed step and the state
includes the skill's one-hot (the hierarchy tells the baseline which skill it is executing).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from qdp.models import ConditionalUnet1D, Normalizer, PointNet
from qdp.policies.cloud_data import N_SKILLS
from qdp.policies.qdp.config import TrainConfig, from_dict
from qdp.policies.qdp.states import EE_DIM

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


DP3_PRESETS = {
    "cpu": (Dp3Config(), TrainConfig(steps=3000, batch_size=32, lr=1e-3, warmup_steps=200, threads=1)),
    "paper": (Dp3Config(n_points=1024, down_dims=(512, 1024, 2048), step_embed_dim=128),
              TrainConfig(steps=100_000, batch_size=256, lr=1e-4, warmup_steps=500, num_workers=8)),
    "tiny": (Dp3Config(n_points=64, encoder_dims=(16, 32), point_feat=16, state_dims=(16,), down_dims=(16, 32),
                       step_embed_dim=16, n_groups=4, inference_steps=4),
             TrainConfig(steps=2, batch_size=4, val_every=2, checkpoint_every=2, log_every=1, warmup_steps=1)),
}


class Dp3Model(nn.Module):
    kind = "dp3"

    def __init__(self, cfg: Dp3Config, normalizers: dict[str, Normalizer]):
        super().__init__()
        from diffusers import DDIMScheduler, DDPMScheduler

        self.cfg = cfg
        self.net = nn.ModuleDict({
            "points": PointNet(3, cfg.encoder_dims, cfg.point_feat, norm="layer"),
            "state": nn.Sequential(*[m for a, b in zip((cfg.n_obs_steps * (EE_DIM + N_SKILLS),) + cfg.state_dims[:-1],
                                                        cfg.state_dims) for m in (nn.Linear(a, b), nn.ReLU())]),
        })
        self.net["unet"] = ConditionalUnet1D(ACTION_DIM, cfg.point_feat + cfg.state_dims[-1], cfg.step_embed_dim,
                                             tuple(cfg.down_dims), cfg.kernel_size, cfg.n_groups)
        missing = {"points", "agent", "action"} - set(normalizers)
        if missing:
            raise ValueError(f"DP3 normalisers missing {sorted(missing)}")
        self.normalizers = normalizers
        kw = dict(num_train_timesteps=cfg.train_steps, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                  prediction_type="sample")
        self.train_scheduler = DDPMScheduler(**kw)
        self.sample_scheduler = DDIMScheduler(**kw, set_alpha_to_one=True, steps_offset=0)

    def export_meta(self) -> dict:
        return {"config": asdict(self.cfg), "normalizers": {k: v.state_dict() for k, v in self.normalizers.items()}}

    @classmethod
    def from_meta(cls, meta: dict) -> "Dp3Model":
        return cls(from_dict(Dp3Config, meta["config"]),
                   {k: Normalizer.from_state_dict(v) for k, v in meta["normalizers"].items()})

    def _cond(self, points: torch.Tensor, agent: torch.Tensor) -> torch.Tensor:
        want = (self.cfg.n_obs_steps, EE_DIM + N_SKILLS)
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got shape {tuple(points.shape)}")
        if agent.dim() != 3 or tuple(agent.shape[1:]) != want:
            raise ValueError(f"agent state must be (B, {want[0]}, {want[1]}), got shape {tuple(agent.shape)}")
        nz = self.normalizers
        f = self.net["points"](nz["points"].normalize(points))
        s = self.net["state"](nz["agent"].normalize(agent).flatten(1))
        return torch.cat([f, s], dim=-1)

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
        sch = self.sample_scheduler
        sch.set_timesteps(self.cfg.inference_steps)
        x = torch.randn((points.shape[0], self.cfg.horizon, ACTION_DIM), generator=generator).to(cond)
        for t in sch.timesteps:
            x = sch.step(self.net["unet"](x, t.to(cond.device), cond), t, x, generator=generator).prev_sample
        return self.normalizers["action"].unnormalize(x)
