"""Per-skill diffusion action decoder (the paper's equations 3 and 4).

A :class:`~qdp.models.ConditionalUnet1D` predicts the noise added to a normalised action chunk
``(B, T, 10)`` (absolute end-effector position, 6-D rotation, gripper command), conditioned on
the flattened queried states ``s = [s_i, s_j, s_e]`` of the last ``n_obs_steps`` steps. Trained
with DDPM (100 steps, squared-cosine schedule, epsilon prediction, clipped samples) using
``diffusers``' schedulers; sampled with DDIM in ``inference_steps`` steps.
"""

from __future__ import annotations

from dataclasses import asdict

import torch
import torch.nn.functional as F
from torch import nn

from qdp.models import ConditionalUnet1D, Normalizer
from qdp.models.diffusion import TracedUnet, ddim_sample_unet, make_schedulers
from qdp.policies.qdp.config import DecoderConfig, from_dict
from qdp.policies.qdp.states import EE_DIM, rot_dim

ACTION_DIM = 10


def cond_dim(cfg: DecoderConfig) -> int:
    """Per-step size of the raw condition ``[s_i, s_j, s_e]``."""
    return 3 + rot_dim(cfg.rotation) + 3 + EE_DIM


def features(cfg: DecoderConfig, cond: torch.Tensor, action: torch.Tensor | None = None):
    """What the network sees of raw ``cond (B, n_obs, cond_dim)`` and ``action (B, T, 10)``.

    With ``cfg.relative`` (our default; the paper uses the raw states and absolute actions), the
    condition gains the offsets ``P_j - P_i`` and ``P_i - p_e`` per step, and action positions are
    taken relative to the end-effector position at the last observed step ``p_e``: millimetre
    offsets then span a far larger share of the normalised range than absolute coordinates, which
    is what a 1.5 mm insertion clearance needs. Rotations and the gripper stay absolute.
    """
    if not cfg.relative:
        return cond, action
    r = rot_dim(cfg.rotation)
    p_i, p_j, p_e = cond[..., :3], cond[..., 3 + r:6 + r], cond[..., 6 + r:9 + r]
    f = torch.cat([cond, p_j - p_i, p_i - p_e], dim=-1)
    if action is None:
        return f, None
    origin = cond[:, -1, 6 + r:9 + r]
    return f, torch.cat([action[..., :3] - origin[:, None], action[..., 3:]], dim=-1)


def shift_held_part(cond: torch.Tensor, action: torch.Tensor, std: tuple[float, float], max_norm: float,
                    prob: float) -> tuple[torch.Tensor, torch.Tensor]:
    """In-hand offset augmentation (:class:`~qdp.policies.qdp.config.DecoderConfig`).

    ``cond (B, n_obs, cond_dim)`` and ``action (B, T, 10)`` raw. Each window whose gripper
    command (``action[..., 9] > 0``: closed) holds over the whole chunk is, with probability
    ``prob``, given an offset ``d ~ N(0, diag(sx, sx, sz))`` (metres, clipped to ``max_norm``):
    the held part's position becomes ``P_i + d`` and the actions' positions ``a - d``. New tensors;
    the inputs are not modified.
    """
    B = cond.shape[0]
    sx, sz = float(std[0]), float(std[1])
    d = torch.randn(B, 3, device=cond.device, dtype=cond.dtype) * cond.new_tensor([sx, sx, sz])
    n = d.norm(dim=-1, keepdim=True)
    d = d * torch.clamp(max_norm / n.clamp_min(1e-12), max=1.0)
    use = (action[..., 9] > 0).all(-1) & (torch.rand(B, device=cond.device) < prob)
    d = d * use[:, None].to(d)
    cond = torch.cat([cond[..., :3] + d[:, None], cond[..., 3:]], dim=-1)
    action = torch.cat([action[..., :3] - d[:, None], action[..., 3:]], dim=-1)
    return cond, action


def feature_dim(cfg: DecoderConfig) -> int:
    return cond_dim(cfg) + (6 if cfg.relative else 0)


class SkillDecoder(nn.Module):
    """One skill's decoder with its normalisers (``cond`` (cond_dim,), ``action`` (10,)).

    Shapes: ``cond (B, n_obs_steps, cond_dim)`` raw states; ``action (B, horizon, 10)`` raw.
    """

    kind = "qdp-decoder"

    def __init__(self, cfg: DecoderConfig, skill: int, normalizers: dict[str, Normalizer]):
        super().__init__()
        self.cfg, self.skill = cfg, int(skill)
        self.cond_dim = cond_dim(cfg)
        self.net = ConditionalUnet1D(ACTION_DIM, feature_dim(cfg) * cfg.n_obs_steps, cfg.step_embed_dim,
                                     tuple(cfg.down_dims), cfg.kernel_size, cfg.n_groups)
        missing = {"cond", "action"} - set(normalizers)
        if missing:
            raise ValueError(f"decoder normalisers missing {sorted(missing)}")
        self.normalizers = normalizers
        if min(cfg.held_offset_std) < 0 or cfg.held_offset_max < 0 or not 0 <= cfg.held_offset_prob <= 1:
            raise ValueError(f"held_offset_std {cfg.held_offset_std} and held_offset_max {cfg.held_offset_max} must be "
                             f">= 0 and held_offset_prob {cfg.held_offset_prob} within [0, 1]")
        self.train_scheduler, self.sample_scheduler = make_schedulers(cfg.train_steps, "epsilon", cfg.timestep_spacing)
        self._samplers = {cfg.timestep_spacing: self.sample_scheduler}
        r = rot_dim(cfg.rotation)
        noise = torch.zeros(self.cond_dim)
        noise[:3] = cfg.cond_noise_pos
        noise[3:3 + r] = cfg.cond_noise_rot
        noise[3 + r:6 + r] = cfg.cond_noise_pos
        self.register_buffer("cond_noise", noise, persistent=False)

    _traced = None

    def use_jit(self, on: bool = True) -> "SkillDecoder":
        """Sample with the U-Net traced and frozen by TorchScript (:class:`~qdp.models.diffusion.TracedUnet`,
        traced once per batch size on first use); off: the eager network. Inference only."""
        self._traced = TracedUnet(self.net) if on else None
        return self

    def export_meta(self) -> dict:
        return {"config": asdict(self.cfg), "skill": self.skill,
                "normalizers": {k: v.state_dict() for k, v in self.normalizers.items()}}

    @classmethod
    def from_meta(cls, meta: dict) -> "SkillDecoder":
        cfg = from_dict(DecoderConfig, meta["config"])
        nz = {k: Normalizer.from_state_dict(v) for k, v in meta["normalizers"].items()}
        return cls(cfg, meta["skill"], nz)

    def _check_cond(self, cond: torch.Tensor) -> None:
        want = (self.cfg.n_obs_steps, self.cond_dim)
        if cond.dim() != 3 or tuple(cond.shape[1:]) != want:
            raise ValueError(f"cond must be (B, {want[0]}, {want[1]}), got shape {tuple(cond.shape)}")

    def _global_cond(self, cond: torch.Tensor) -> torch.Tensor:
        return self.normalizers["cond"].normalize(cond).flatten(1)

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        cond, action = batch["cond"], batch["action"]
        self._check_cond(cond)
        if self.training and any(v > 0 for v in self.cfg.held_offset_std):
            cond, action = shift_held_part(cond, action, self.cfg.held_offset_std, self.cfg.held_offset_max,
                                           self.cfg.held_offset_prob)
        if self.training and bool((self.cond_noise > 0).any()):
            cond = cond + torch.randn_like(cond) * self.cond_noise.to(cond)
        cond, action = features(self.cfg, cond, action)
        x0 = self.normalizers["action"].normalize(action)
        noise = torch.randn_like(x0)
        k = torch.randint(0, self.cfg.train_steps, (x0.shape[0],), device=x0.device)
        xk = self.train_scheduler.add_noise(x0, noise, k)
        pred = self.net(xk, k, self._global_cond(cond))
        loss = F.mse_loss(pred, noise)
        return loss, {"loss": loss.item()}

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None,
               steps: int | None = None, spacing: str | None = None) -> torch.Tensor:
        """DDIM-sample raw action chunks ``(B, horizon, 10)`` for raw ``cond``; ``steps`` and
        ``spacing`` override the config's ``inference_steps`` and ``timestep_spacing``."""
        self._check_cond(cond)
        spacing = spacing or self.cfg.timestep_spacing
        if spacing not in self._samplers:
            self._samplers[spacing] = make_schedulers(self.cfg.train_steps, "epsilon", spacing)[1]
        g = self._global_cond(features(self.cfg, cond)[0])
        x = ddim_sample_unet(self.net, g, (cond.shape[0], self.cfg.horizon, ACTION_DIM),
                             self._samplers[spacing], steps or self.cfg.inference_steps, cond, generator,
                             run=self._traced)
        a = self.normalizers["action"].unnormalize(x)
        if self.cfg.relative:
            r = rot_dim(self.cfg.rotation)
            a = torch.cat([a[..., :3] + cond[:, -1, 6 + r:9 + r][:, None], a[..., 3:]], dim=-1)
        return a
