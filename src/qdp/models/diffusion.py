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
                     like: torch.Tensor, generator: torch.Generator | None = None, run=None) -> torch.Tensor:
    """:func:`ddim_sample` for a :class:`~qdp.models.ConditionalUnet1D`: the FiLM parameters of
    every denoising step are computed in one product before the loop (``net.films``), since the
    condition does not change between steps. ``run(x, films)``: what evaluates the network
    (default ``net(x, films=films)``; e.g. a :class:`TracedUnet`)."""
    scheduler.set_timesteps(steps)
    films = net.films(scheduler.timesteps, global_cond, batch=shape[0])
    by_step = {int(t): f for t, f in zip(scheduler.timesteps, films)}
    run = run or (lambda x, f: net(x, films=f))
    return ddim_sample(lambda x, t: run(x, by_step[int(t)]), shape, scheduler, steps, like, generator)


class TracedUnet:
    """A :class:`~qdp.models.ConditionalUnet1D`'s denoising pass ``(x, films) -> eps``, traced and
    frozen by TorchScript once per input shape (``torch.jit.trace`` + ``torch.jit.freeze``), which
    fuses its many small operations — at batch 1 on a CPU the eager pass is bound by their
    overhead. Each trace is checked against the eager pass on its first input; one that differs
    by more than ``atol`` is not used (the eager pass runs instead). Inference only. TorchScript
    is deprecated in PyTorch 2.x; its successor, ``torch.compile``, needs a C++ tool chain on a
    CPU, which a plain install does not bring — hence this opt-in (``qdp eval --jit``)."""

    def __init__(self, net, atol: float = 1e-4):
        self.net, self.atol = net, atol
        self._traced: dict[tuple, object] = {}

    def __call__(self, x: torch.Tensor, films: torch.Tensor) -> torch.Tensor:
        key = (tuple(x.shape), tuple(films.shape), x.device.type, x.dtype)
        fn = self._traced.get(key)
        if fn is None:
            fn = self._traced[key] = self._trace(x, films)
        return fn(x, films)

    def _trace(self, x, films):
        net = self.net

        class _Pass(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.net = net

            def forward(self, a, f):
                return self.net(a, films=f)

        eager = (lambda a, f: net(a, films=f))
        import warnings

        try:
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore", torch.jit.TracerWarning)  # shape checks: one trace per shape
                warnings.simplefilter("ignore", DeprecationWarning)  # TorchScript is deprecated in PyTorch 2.x
                traced = torch.jit.freeze(torch.jit.trace(_Pass().eval(), (x, films), check_trace=False))
                ok = torch.allclose(traced(x, films), eager(x, films), atol=self.atol, rtol=0)
        except (RuntimeError, torch.jit.Error):  # a network TorchScript cannot trace: stay eager
            return eager
        return traced if ok else eager
