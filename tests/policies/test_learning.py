"""Each model can learn: on one small, fixed batch its training loss falls 100-fold.

Tiny configurations, CPU, seeded, a few seconds each. For the diffusion models the noise and the
diffusion steps the loss draws are fixed (the global RNG is re-seeded before every loss), so the
target does not move and a working model and loss memorise it; a broken gradient path, a loss
that ignores the network's output or a frozen optimiser leave the loss where it started.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from qdp.models import Normalizer
from qdp.policies.qdp.config import get_preset, override
from qdp.policies.qdp.states import EE_DIM, rot_dim

TINY = get_preset("tiny")
B = 8  # windows in the batch
FALL = 100.0


def _fit(model: torch.nn.Module, batch: dict, steps: int, lr: float, seed: int = 0) -> tuple[float, float]:
    """Adam on ``model.compute_loss(batch)`` for ``steps`` steps, the RNG re-seeded before every
    loss (fixed noise, diffusion steps and crop jitter); returns (first loss, loss after training)."""
    torch.manual_seed(seed)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    first = None
    for _ in range(steps):
        torch.manual_seed(seed + 1)
        loss, _ = model.compute_loss(batch)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    torch.manual_seed(seed + 1)
    with torch.no_grad():
        last = float(model.compute_loss(batch)[0])
    return first, last


def _normalizers(**arrays) -> dict[str, Normalizer]:
    return {k: Normalizer.fit(v.reshape(-1, v.shape[-1]).numpy()) for k, v in arrays.items()}


def _ee(g: torch.Generator, *lead) -> torch.Tensor:
    return torch.rand(*lead, EE_DIM, generator=g) * 0.4 - 0.2


def _encoder(refine: bool):
    from qdp.policies.qdp.encoder import QueryCentricEncoder

    cfg = override(TINY.encoder, refine=refine, refine_points=16, refine_dims=(16, 32), refine_feat=32)
    g = torch.Generator().manual_seed(0)
    r = rot_dim(cfg.rotation)
    batch = {
        "points": torch.rand(B, cfg.n_points, 3, generator=g) * 0.3 - 0.15,
        "ee": _ee(g, B),
        "query": torch.stack([torch.randint(0, 4, (B,), generator=g), torch.randint(0, 5, (B,), generator=g),
                              torch.randint(-1, 4, (B,), generator=g)], dim=-1),
        "part_pos": torch.rand(B, 3, generator=g) * 0.2 - 0.1,
        "part_rot": torch.rand(B, r, generator=g) * 2 - 1,
        "contact_pos": torch.rand(B, 3, generator=g) * 0.2 - 0.1,
    }
    batch["contact_mask"] = (batch["query"][:, 2] >= 0).float()
    target = torch.cat([batch["part_pos"], batch["part_rot"], batch["contact_pos"]], -1)
    nz = _normalizers(points=batch["points"], ee=batch["ee"], target=target)
    return QueryCentricEncoder(cfg, 4, 5, 4, nz), batch


def _decoder():
    from qdp.policies.qdp.decoder import SkillDecoder, cond_dim

    cfg = override(TINY.decoder, cond_noise_pos=0.0, cond_noise_rot=0.0)
    g = torch.Generator().manual_seed(0)
    batch = {"cond": torch.rand(B, cfg.n_obs_steps, cond_dim(cfg), generator=g) * 0.4 - 0.2,
             "action": torch.rand(B, cfg.horizon, 10, generator=g) * 0.4 - 0.2}
    from qdp.policies.qdp.decoder import features

    f, a = features(cfg, batch["cond"], batch["action"])
    nz = _normalizers(cond=f, action=a)
    return SkillDecoder(cfg, 1, nz), batch


def _baseline(kind: str):
    from qdp.policies.baselines import presets
    from qdp.policies.bc.modeling import BcModel
    from qdp.policies.cloud_data import N_SKILLS
    from qdp.policies.dp3.modeling import Dp3Model

    cfg, _ = presets(kind)["tiny"]
    g = torch.Generator().manual_seed(0)
    batch = {"points": torch.rand(B, cfg.n_points, 3, generator=g) * 0.3 - 0.15,
             "agent": torch.cat([_ee(g, B, cfg.n_obs_steps), torch.zeros(B, cfg.n_obs_steps, N_SKILLS)], -1),
             "action": torch.rand(B, cfg.horizon, 10, generator=g) * 0.4 - 0.2}
    nz = _normalizers(**batch)
    return {"bc": BcModel, "dp3": Dp3Model}[kind](cfg, nz), batch


CASES = {  # model builder, Adam steps, learning rate (each falls some 400-fold or more: a margin)
    "encoder": (lambda: _encoder(False), 100, 1e-2),
    "encoder-refine": (lambda: _encoder(True), 100, 1e-2),
    "decoder": (_decoder, 150, 1e-2),
    "bc": (lambda: _baseline("bc"), 150, 3e-3),
    "dp3": (lambda: _baseline("dp3"), 200, 1e-2),
}
SLOW = {"dp3"}  # about 4 s alone on 2 cores; the others take 0.5 to 3 s


@pytest.fixture(autouse=True)
def _one_thread_and_no_trace():
    """One torch thread (these tiny models gain nothing from more, and a shared machine thrashes);
    the global RNG is given back as it was, so later tests do not depend on these running."""
    n, state = torch.get_num_threads(), torch.get_rng_state()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
    torch.set_rng_state(state)


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in CASES])
def test_the_loss_on_one_small_batch_falls_a_hundredfold(name):
    build, steps, lr = CASES[name]
    torch.manual_seed(0)
    model, batch = build()
    t0 = time.perf_counter()
    first, last = _fit(model, batch, steps, lr)
    dt = time.perf_counter() - t0
    assert np.isfinite(first) and first > 0
    assert last <= first / FALL, f"{name}: loss {first:.4g} -> {last:.4g} in {steps} steps ({dt:.1f} s)"
