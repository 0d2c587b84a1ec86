"""Diffusion helpers shared by every diffusion policy (QDP's decoders, DP3): ``diffusers``'
schedulers with Diffusion Policy's settings, and the DDIM sampling loop."""

from __future__ import annotations

from typing import Callable

import torch


SPACINGS = ("leading", "trailing", "linspace")


def check_spacing(spacing: str) -> str:
    """``spacing`` if it is a DDIM timestep spacing, else a ``ValueError`` naming the choices."""
    if spacing not in SPACINGS:
        raise ValueError(f"unknown DDIM timestep spacing {spacing!r}; choose one of {list(SPACINGS)}")
    return spacing


def make_schedulers(train_steps: int = 100, prediction_type: str = "epsilon", spacing: str = "leading"):
    """``(DDPM for training, DDIM for sampling)``: squared-cosine schedule, clipped samples.

    ``spacing`` places the DDIM steps (``diffusers``' ``timestep_spacing``): ``leading``, Diffusion
    Policy's, starts ``train_steps / steps`` below the last training step (at 75 of 100 for 4
    steps, where a quarter of the signal is left, so the pure noise it starts from is off the
    schedule); ``trailing`` starts at the last step (99), which is what few steps need.
    """
    from diffusers import DDIMScheduler, DDPMScheduler

    check_spacing(spacing)
    kw = dict(num_train_timesteps=train_steps, beta_schedule="squaredcos_cap_v2", clip_sample=True,
              prediction_type=prediction_type)
    return (DDPMScheduler(**kw, variance_type="fixed_small"),
            DDIMScheduler(**kw, set_alpha_to_one=True, steps_offset=0, timestep_spacing=spacing))


@torch.no_grad()
def ddim_sample(denoise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], shape: tuple[int, ...], scheduler,
                steps: int, like: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Run ``steps`` DDIM steps from Gaussian noise of ``shape`` (drawn on the CPU so a seeded
    generator gives the same chunk on any device); ``denoise(x, t)`` is the network's output."""
    scheduler.set_timesteps(steps)
    x = torch.randn(shape, generator=generator, device="cpu").to(like)
    for t in scheduler.timesteps:
        x = scheduler.step(denoise(x, t.to(like.device)), t, x, generator=generator).prev_sample
    return x


@torch.no_grad()
def ddim_sample_unet(net, global_cond: torch.Tensor | None, shape: tuple[int, ...], scheduler, steps: int,
                     like: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """:func:`ddim_sample` for a :class:`~qdp.models.ConditionalUnet1D`: the FiLM parameters of
    every denoising step are computed in one product before the loop (``net.films``), since the
    condition does not change between steps."""
    scheduler.set_timesteps(steps)
    films = net.films(scheduler.timesteps, global_cond, batch=shape[0])
    by_step = {int(t): f for t, f in zip(scheduler.timesteps, films)}
    return ddim_sample(lambda x, t: net(x, films=by_step[int(t)]), shape, scheduler, steps, like, generator)
