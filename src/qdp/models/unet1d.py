"""Temporal-convolution U-Net with FiLM conditioning, after Diffusion Policy's ConditionalUnet1D.

The network denoises an action chunk ``(B, T, A)``: 1-D convolutions run over time, each residual
block is modulated by a FiLM scale and bias computed from the diffusion-step embedding
concatenated with a global condition (here the queried states). Down-sampling halves ``T`` at
every level but the last, so ``T`` must be divisible by ``2 ** (len(down_dims) - 1)``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class SinusoidalPosEmb(nn.Module):
    """``(B,)`` diffusion steps -> ``(B, dim)`` sinusoidal features."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"embedding size must be even, got {dim}")
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * (-math.log(10000.0) / (half - 1)))
        x = t.float()[:, None] * freq[None]
        return torch.cat([x.sin(), x.cos()], dim=-1)


class Conv1d(nn.Conv1d):
    """``nn.Conv1d`` (stride 1, same padding) that, without autograd, runs as one matrix product
    over the unfolded input: for the short sequences here (``T`` = 16, 8, 4) and batch 1,
    PyTorch's CPU convolution falls back to a path that costs several times the product itself.
    Same weights and state dict as ``nn.Conv1d``; equal outputs up to float rounding. Set the class
    attribute ``im2col = False`` to run PyTorch's convolution everywhere (benchmarks compare both)."""

    im2col: bool = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.im2col or torch.is_grad_enabled() or x.device.type != "cpu" or self.stride[0] != 1 or self.groups != 1 \
                or self.dilation[0] != 1 or self.bias is None or self.padding_mode != "zeros" or isinstance(self.padding, str):
            return super().forward(x)
        B, C, T = x.shape
        k, pad = self.kernel_size[0], self.padding[0]
        cols = F.pad(x, (pad, pad)).unfold(2, k, 1).permute(0, 2, 1, 3).reshape(B * T, C * k)  # (B*T, C*k)
        y = torch.addmm(self.bias, cols, self.weight.reshape(self.out_channels, C * k).t())  # (B*T, C_out)
        return y.reshape(B, T, self.out_channels).transpose(1, 2)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish, length-preserving."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int = 8):
        super().__init__(
            Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; the first one's output is FiLM-modulated by the condition
    (``scale * x + bias`` per channel when ``predict_scale``, else ``x + bias``)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int = 5, n_groups: int = 8,
                 predict_scale: bool = True):
        super().__init__()
        self.blocks = nn.ModuleList([
            Conv1dBlock(c_in, c_out, kernel_size, n_groups),
            Conv1dBlock(c_out, c_out, kernel_size, n_groups),
        ])
        self.predict_scale = predict_scale
        self.c_out = c_out
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, c_out * (2 if predict_scale else 1)))
        self.residual = Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None, film: torch.Tensor | None = None) -> torch.Tensor:
        """``x (B, C_in, T)``, ``cond (B, cond_dim)`` -> ``(B, C_out, T)``; or, instead of ``cond``,
        this block's precomputed ``film = cond_encoder(cond)`` ``(B, film_dim)``."""
        out = self.blocks[0](x)
        film = (self.cond_encoder(cond) if film is None else film).unsqueeze(-1)
        if self.predict_scale:
            scale, bias = film[:, : self.c_out], film[:, self.c_out:]
            out = scale * out + bias
        else:
            out = out + film
        out = self.blocks[1](out)
        return out + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Noise-prediction network ``eps(a^k, k, s)``.

    Args:
        action_dim: ``A``, features per action.
        global_cond_dim: size of the flattened condition ``s`` (0 for none).
        diffusion_step_embed_dim: size of the step embedding (DP: 256).
        down_dims: channel widths per level (DP: ``(256, 512, 1024)``).
        kernel_size, n_groups, cond_predict_scale: as in Diffusion Policy (5, 8, True).

    Shapes: ``sample (B, T, A)``, ``timestep (B,)`` or scalar, ``global_cond (B, global_cond_dim)``
    -> ``(B, T, A)``.
    """

    def __init__(self, action_dim: int, global_cond_dim: int, diffusion_step_embed_dim: int = 256,
                 down_dims: tuple[int, ...] = (256, 512, 1024), kernel_size: int = 5, n_groups: int = 8,
                 cond_predict_scale: bool = True):
        super().__init__()
        dsed = diffusion_step_embed_dim
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed)
        )
        cond_dim = dsed + global_cond_dim
        self.global_cond_dim = global_cond_dim
        self.levels = len(down_dims)
        dims = [action_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))

        def res(a, b):
            return ConditionalResidualBlock1D(a, b, cond_dim, kernel_size, n_groups, cond_predict_scale)

        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([
                res(a, b), res(b, b),
                nn.Conv1d(b, b, 3, stride=2, padding=1) if not last else nn.Identity(),
            ]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([res(mid, mid), res(mid, mid)])
        self.up = nn.ModuleList()
        for a, b in reversed(pairs[1:]):
            self.up.append(nn.ModuleList([
                res(b * 2, a), res(a, a), nn.ConvTranspose1d(a, a, 4, stride=2, padding=1),
            ]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
                                   Conv1d(down_dims[0], action_dim, 1))
        # residual blocks in the order forward() runs them (plain list: no second registration)
        self._res_order = [m for lvl in self.down for m in lvl[:2]] + list(self.mid) + \
            [m for lvl in self.up for m in lvl[:2]]

    def films(self, timesteps: torch.Tensor, global_cond: torch.Tensor | None, batch: int | None = None) -> torch.Tensor:
        """Every residual block's FiLM parameters for every step at once: ``timesteps (S,)`` and
        ``global_cond (B, global_cond_dim)`` -> ``(S, B, F)``, F the blocks' FiLM sizes summed.

        The blocks' condition encoders all read the same ``mish(cond)``, so one matrix product
        with their stacked weights replaces one small product per block and per denoising step;
        pass ``films[k]`` to :meth:`forward` for step ``timesteps[k]``. Same values as the
        per-block path up to float rounding.
        """
        if global_cond is not None:
            batch = global_cond.shape[0]
        if batch is None:
            raise ValueError("films() needs global_cond or batch")
        t = torch.as_tensor(timesteps).reshape(-1).to(self.final[1].weight.device)
        emb = self.step_encoder(t)  # (S, dsed)
        S = emb.shape[0]
        cond = emb[:, None].expand(S, batch, emb.shape[-1])
        if self.global_cond_dim:
            self._check_cond(global_cond, batch)
            cond = torch.cat([cond, global_cond[None].expand(S, batch, global_cond.shape[-1])], dim=-1)
        lin = [m.cond_encoder[1] for m in self._res_order]
        w = torch.cat([m.weight for m in lin])
        b = torch.cat([m.bias for m in lin])
        return F.linear(F.mish(cond), w, b)

    def _check_cond(self, global_cond, B: int) -> None:
        if global_cond is None or global_cond.shape != (B, self.global_cond_dim):
            got = None if global_cond is None else tuple(global_cond.shape)
            raise ValueError(f"global_cond must be ({B}, {self.global_cond_dim}), got {got}")

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor | int | None = None,
                global_cond: torch.Tensor | None = None, films: torch.Tensor | None = None):
        """Predicted noise ``(B, T, A)``; give ``timestep`` (and ``global_cond``), or one step's
        precomputed ``films (B, F)`` from :meth:`films`."""
        if sample.dim() != 3:
            raise ValueError(f"sample must be (B, T, A), got shape {tuple(sample.shape)}")
        B, T, _ = sample.shape
        if T % (2 ** (self.levels - 1)):
            raise ValueError(f"horizon {T} must be divisible by {2 ** (self.levels - 1)} for {self.levels} levels")
        cond, pieces = None, [None] * len(self._res_order)
        if films is None:
            if timestep is None:
                raise ValueError("forward() needs a timestep or precomputed films")
            t = torch.as_tensor(timestep, device=sample.device)
            if t.dim() == 0:
                t = t.expand(B)
            cond = self.step_encoder(t)
            if self.global_cond_dim:
                self._check_cond(global_cond, B)
                cond = torch.cat([cond, global_cond], dim=-1)
        else:
            sizes = [m.cond_encoder[1].out_features for m in self._res_order]
            if films.shape != (B, sum(sizes)):
                raise ValueError(f"films must be ({B}, {sum(sizes)}), got {tuple(films.shape)}")
            pieces = list(films.split(sizes, dim=-1))
        blocks = iter(zip(self._res_order, pieces))

        def res(x):
            m, film = next(blocks)
            return m(x, cond, film)

        x = sample.transpose(1, 2)  # (B, A, T)
        skips = []
        for _, _, down in self.down:
            x = res(res(x))
            skips.append(x)
            x = down(x)
        for _ in self.mid:
            x = res(x)
        for _, _, up in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = res(res(x))
            x = up(x)
        return self.final(x).transpose(1, 2)
