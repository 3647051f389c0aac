"""The fused Linear + GELU path (mbq.model.fused): same function, taken only where allowed."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch.profiler import ProfilerActivity, profile

from mbq.model import load_model
from mbq.model.fused import FUSED_LINEAR_GELU, can_fuse, linear_act
from mbq.plan.protocol import Latent
from mbq.quant.w8a8 import W8A8Linear

needs_fused = pytest.mark.skipif(not FUSED_LINEAR_GELU, reason="oneDNN's fused linear is not available here")


def _layer(i: int, o: int, bias: bool = True, seed: int = 0) -> nn.Linear:
    torch.manual_seed(seed)
    return nn.Linear(i, o, bias=bias)


@pytest.mark.parametrize("shape,out,bias", [((7, 16, 68), 272, True), ((300, 48), 192, True), ((5, 3, 40), 24, False)])
def test_matches_the_unfused_modules(shape, out, bias):
    lin, act = _layer(shape[-1], out, bias), nn.GELU()
    x = torch.randn(shape, generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        got, want = linear_act(x, lin, act), act(lin(x))
    assert got.shape == want.shape
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


@needs_fused
def test_bit_identical_for_the_default_models_mlps():
    m = load_model("default")
    mlps = [(ff.net[1], ff.net[2]) for _, ff in m.predictor.transformer.layers]
    mlps += [(b.mlp.fc1, b.mlp.act) for b in m.encoder.blocks]
    assert len(mlps) == 18
    g = torch.Generator().manual_seed(2)
    with torch.inference_mode():
        for fc1, act in mlps:
            x = torch.randn((512, fc1.in_features), generator=g)
            assert can_fuse(x, fc1, act)
            assert torch.equal(linear_act(x, fc1, act), act(fc1(x)))


@needs_fused
def test_rows_do_not_depend_on_the_batch():
    lin, act = _layer(404, 2048), nn.GELU()  # DINO-WM's predictor MLP width
    x = torch.randn((700, 404), generator=torch.Generator().manual_seed(3))
    with torch.inference_mode():
        full = linear_act(x, lin, act)
        for n in (2, 7, 33, 500):
            assert torch.equal(linear_act(x[:n], lin, act), full[:n])


def test_unfused_where_not_allowed():
    lin, x = _layer(16, 32), torch.randn(8, 16)
    with torch.inference_mode():
        assert not can_fuse(x, lin, nn.GELU(approximate="tanh"))
        assert not can_fuse(x, lin, nn.ReLU())
        assert not can_fuse(x.double(), _layer(16, 32).double(), nn.GELU())
        assert not can_fuse(x, W8A8Linear.from_linear(lin), nn.GELU())
    assert not can_fuse(x, lin, nn.GELU())  # autograd on: training keeps the plain modules
    y = linear_act(x.requires_grad_(), lin, nn.GELU())
    y.sum().backward()
    assert lin.weight.grad is not None


def _ops(fn) -> set[str]:
    with profile(activities=[ProfilerActivity.CPU]) as p:
        fn()
    return {e.key for e in p.key_averages()}


@needs_fused
def test_the_planners_rollout_takes_the_fused_path():
    m = load_model("default")
    cfg = m.config
    z0 = Latent(torch.randn(64, 1, cfg.num_patches, cfg.visual_dim), torch.randn(64, 1, cfg.proprio_emb_dim))
    acts = torch.randn(64, 3, cfg.frameskip * cfg.action_dim)
    with torch.inference_mode():
        assert "mkldnn::_linear_pointwise" in _ops(lambda: m.rollout(z0, acts))
    assert "mkldnn::_linear_pointwise" not in _ops(lambda: m.rollout(z0, acts).visual.sum().backward())
