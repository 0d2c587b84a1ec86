"""Network blocks shared by the policies: PointNet, the FiLM U-Net and its inference paths, normalisation, EMA."""

import numpy as np
import pytest
import torch

from qdp.models import EMA, ConditionalUnet1D, Normalizer, PointNet


def test_pointnet_is_invariant_to_point_order_and_gives_the_feature_size():
    torch.manual_seed(0)
    net = PointNet(3, (16, 32), 24).eval()
    x = torch.randn(2, 50, 3)
    y = net(x)
    assert y.shape == (2, 24)
    assert torch.allclose(net(x[:, torch.randperm(50)]), y, atol=1e-6)


def test_unet_keeps_the_chunk_shape_and_uses_the_condition():
    torch.manual_seed(0)
    net = ConditionalUnet1D(10, 12, 16, (16, 32, 64), n_groups=4).eval()
    x, c = torch.randn(3, 16, 10), torch.randn(3, 12)
    y = net(x, torch.tensor([1, 5, 9]), c)
    assert y.shape == x.shape
    assert not torch.allclose(net(x, torch.tensor([1, 5, 9]), c + 1.0), y)
    with pytest.raises(ValueError, match="divisible"):
        net(torch.randn(1, 10, 10), 0, torch.randn(1, 12))
    with pytest.raises(ValueError, match="global_cond"):
        net(x, 0, torch.randn(3, 5))


def test_inference_convolution_matches_pytorchs_and_training_keeps_autograd():
    from qdp.models.unet1d import Conv1d

    torch.manual_seed(0)
    for k, B in ((5, 1), (5, 3), (1, 2)):
        conv = Conv1d(12, 20, k, padding=k // 2)
        ref = torch.nn.Conv1d(12, 20, k, padding=k // 2)
        ref.load_state_dict(conv.state_dict())
        x = torch.randn(B, 12, 8)
        with torch.no_grad():
            y = conv(x)
            assert y.shape == (B, 20, 8) and torch.allclose(y, ref(x), atol=1e-5)
    y = conv(torch.randn(2, 12, 8, requires_grad=True))
    y.sum().backward()
    assert conv.weight.grad is not None


def test_precomputed_films_give_the_per_block_output_and_sampling_uses_them():
    from qdp.models.diffusion import ddim_sample, ddim_sample_unet, make_schedulers

    torch.manual_seed(0)
    net = ConditionalUnet1D(10, 12, 16, (16, 32, 64), n_groups=4).eval()
    x, c, ts = torch.randn(3, 16, 10), torch.randn(3, 12), torch.tensor([90, 41, 3])
    with torch.no_grad():
        films = net.films(ts, c)
        assert films.shape[:2] == (3, 3)
        for k, t in enumerate(ts):
            assert torch.allclose(net(x, t, c), net(x, films=films[k]), atol=1e-5)
        _, ddim = make_schedulers()
        a = ddim_sample_unet(net, c, (3, 16, 10), ddim, 4, c, torch.Generator().manual_seed(1))
        b = ddim_sample(lambda y, t: net(y, t, c), (3, 16, 10), ddim, 4, c, torch.Generator().manual_seed(1))
        assert torch.allclose(a, b, atol=1e-5)
    with pytest.raises(ValueError, match="films must be"):
        net(x, films=films[0][:, :5])
    with pytest.raises(ValueError, match="timestep or precomputed films"):
        net(x)


def test_normalizer_round_trip_and_constant_features():
    x = np.array([[0.0, 5.0, 1.0], [2.0, 5.0, 3.0]])
    n = Normalizer.fit(x)
    t = torch.tensor(x, dtype=torch.float32)
    y = n.normalize(t)
    assert torch.allclose(y[:, 0], torch.tensor([-1.0, 1.0])) and torch.all(y[:, 1] == 0)
    assert torch.allclose(n.unnormalize(y), t, atol=1e-6)
    assert torch.allclose(Normalizer.from_state_dict(n.state_dict()).normalize(t), y)
    with pytest.raises(ValueError, match="size 3"):
        n.normalize(torch.zeros(2, 4))


def test_ema_warms_up_then_averages():
    m = torch.nn.Linear(2, 1)
    e = EMA(m)
    assert e.decay() == 0.0  # first update copies the weights
    e.step = 10_000
    assert 0.99 < e.decay() <= 0.9999
