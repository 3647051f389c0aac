"""w8a8: int8 weights, dynamic per-token int8 activations, exact int8 products.

Checked against naive float64 references written out here, against fp32 (bounded relative error on
random inputs), as a variant of its own, through packed artifacts, and inside the planner.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from mbq.errors import ConfigError, UnknownNameError
from mbq.model import build_model
from mbq.plan import Budget, EpisodeSpec, episode_noise_seed, plan_episodes
from mbq.quant import apply_variant, load_artifact, resolve_variant, size_report, write_artifact
from mbq.quant import w8a8 as w8
from mbq.quant.w8a8 import W8A8Linear, count_w8a8_layers, int8_matmul, quantize_activations


def _rand_int8(shape, g):
    return torch.randint(-127, 128, shape, dtype=torch.int8, generator=g)


@pytest.mark.parametrize("m,k,n", [(1, 3, 5), (33, 68, 192), (40, 1100, 24)])
def test_int8_matmul_is_exact_on_both_backends(monkeypatch, m, k, n):
    g = torch.Generator().manual_seed(m + k)
    a, b = _rand_int8((m, k), g), _rand_int8((k, n), g)
    want = a.long() @ b.long()
    # torch._int_mm itself, whatever its probe said of it on this machine
    monkeypatch.setattr(w8, "_INT_MM_SHAPES", {(k, n): True})
    got = int8_matmul(a, b)
    assert got.dtype == torch.int32 and torch.equal(got.long(), want)
    monkeypatch.setattr(w8, "INT_MM_CPU", False)  # the documented float fallback (float64 for k > 1040)
    assert torch.equal(int8_matmul(a, b).long(), want)


def test_activation_codes_match_a_naive_per_token_reference():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(50, 37, generator=g) * torch.logspace(-3, 2, 50)[:, None]
    x[7] = 0.0
    codes, scale = quantize_activations(x)
    xd = x.double()
    amax = xd.abs().amax(dim=1, keepdim=True).clamp(min=w8.ACT_EPS)
    ref = torch.round(xd * (127.0 / amax))
    # float32 vs float64 may disagree only on exact .5 ties, which random inputs do not hit
    assert torch.equal(codes.long(), ref.long())
    assert codes.abs().max() == 127 and torch.all(codes[7] == 0)
    assert codes.dtype == torch.int8 and scale.shape == (50, 1)
    # every row uses its own scale: the largest entry of each (non-zero) row maps to +-127
    assert torch.all(codes.abs().amax(dim=1)[torch.arange(50) != 7] == 127)
    err = (codes.double() * scale.double() - xd).abs()
    assert torch.all(err <= scale.double() / 2 * (1 + 1e-5))


def test_w8a8_linear_against_reference_and_fp32():
    g = torch.Generator().manual_seed(5)
    lin = nn.Linear(68, 136)
    with torch.no_grad():
        lin.weight.copy_(torch.randn(136, 68, generator=g) * 0.05)
        lin.bias.copy_(torch.randn(136, generator=g) * 0.1)
    q = W8A8Linear.from_linear(lin)
    assert q.weight_t.dtype == torch.int8 and q.weight_t.shape == (68, 136)
    x = torch.randn(4, 300, 68, generator=g)
    with torch.inference_mode():
        y = q(x)
        y_fp = lin(x)
    # naive reference of the definition, in float64
    wd = lin.weight.double()
    sw = wd.abs().amax(dim=1).clamp(min=1e-8) / 127
    qw = torch.round(wd / sw[:, None])
    xd = x.reshape(-1, 68).double()
    amax = xd.abs().amax(dim=1, keepdim=True).clamp(min=w8.ACT_EPS)
    qx = torch.round(xd * (127 / amax))
    ref = (qx @ qw.T) * (amax / 127) * sw[None, :] + lin.bias.double()
    torch.testing.assert_close(y.reshape(-1, 136).double(), ref, rtol=1e-5, atol=1e-5)
    rel = ((y - y_fp).norm() / y_fp.norm()).item()
    assert 0 < rel < 0.02, rel  # quantizes something, and not much


def test_w8a8_is_a_variant_of_its_own(tmp_path):
    m = build_model("tiny", seed=0).eval()
    rv = resolve_variant("w8a8", m)
    r8 = resolve_variant("uniform_int8", m)
    assert rv.method == "w8a8" and rv.family == "uniform" and set(rv.bitmap.values()) == {8}
    assert rv.content_hash != r8.content_hash and rv.bitmap == r8.bitmap
    assert type(rv).from_json(rv.to_json()).content_hash == rv.content_hash
    # same stored weights, so the same paper size as uniform_int8
    assert size_report(m, rv).total_mib == size_report(m, r8).total_mib
    with pytest.raises(UnknownNameError):
        resolve_variant("w8a8_asym", m)
    bad = tmp_path / "w4.toml"
    bad.write_text('default = 4\n[method]\nname = "w8a8"\n')
    with pytest.raises(ConfigError):
        apply_variant(m, resolve_variant(bad, m))


def test_apply_and_artifact_run_int8_layers_bit_identically(tmp_path):
    m = build_model("tiny", seed=1).eval()
    rv = resolve_variant("w8a8", m)
    q = apply_variant(m, rv)
    n_lin = sum(isinstance(mod, nn.Linear) for name, mod in m.named_modules() if name.split(".")[0] in ("encoder", "predictor"))
    assert count_w8a8_layers(q) == n_lin and count_w8a8_layers(m) == 0
    # no float copy of a quantized weight is kept
    assert not any(k.endswith("to_qkv.weight") or k.endswith("attn.qkv.weight") for k in q.state_dict())
    loaded = load_artifact(write_artifact(m, rv, tmp_path / "a").folder, m)
    assert count_w8a8_layers(loaded) == n_lin
    g = torch.Generator().manual_seed(2)
    imgs = torch.randint(0, 256, (40, 16, 16, 3), dtype=torch.uint8, generator=g)
    prop = torch.rand(40, 2, generator=g) * 50 + 7
    acts = torch.randn(40, 3, 10, generator=g)
    with torch.inference_mode():
        a = q.rollout(q.encode(imgs, prop), acts)
        b = loaded.rollout(loaded.encode(imgs, prop), acts)
        f = m.rollout(m.encode(imgs, prop), acts)
    assert torch.equal(a.visual, b.visual) and torch.equal(a.proprio, b.proprio)
    assert not torch.equal(a.visual, f.visual)
    assert ((a.visual - f.visual).norm() / f.visual.norm()).item() < 0.05


def test_artifact_builds_int8_layers_from_the_stored_codes(tmp_path, monkeypatch):
    m = build_model("tiny", seed=3).eval()
    rv = resolve_variant("w8a8", m)
    folder = write_artifact(m, rv, tmp_path / "a").folder
    import mbq.quant.artifact as art

    dequantized = []
    real = art._load_weight
    monkeypatch.setattr(art, "_load_weight", lambda *a: dequantized.append(a[1]) or real(*a))
    monkeypatch.setattr(W8A8Linear, "from_linear", classmethod(lambda cls, lin: pytest.fail("re-quantized a float weight")))
    loaded = load_artifact(folder, m)
    assert dequantized == []  # every 8-bit layer came straight from its codes
    q = apply_variant(m, rv)  # re-quantizes nothing either: it hands its codes to finalize
    template = {id(mod) for mod in m.modules()}
    for (name, a), (_, b) in zip(q.named_modules(), loaded.named_modules()):
        assert type(a) is type(b), name
        if isinstance(a, W8A8Linear):
            assert id(b) not in template
            assert torch.equal(a.weight_t, b.weight_t) and torch.equal(a.weight_scale, b.weight_scale)
            assert (a.bias is None) == (b.bias is None) and (a.bias is None or torch.equal(a.bias, b.bias))
    assert count_w8a8_layers(m) == 0  # the template is untouched


def test_predictor_only_w8a8_from_a_bit_map(tmp_path):
    m = build_model("tiny", seed=0).eval()
    f = tmp_path / "pred.toml"
    f.write_text('default = 8\n[bits]\n"encoder.*" = 32\n[method]\nname = "w8a8"\n')
    q = apply_variant(m, resolve_variant(f, m))
    kinds = {name.split(".")[0]: type(mod).__name__ for name, mod in q.named_modules()
             if isinstance(mod, (nn.Linear, W8A8Linear))}
    assert kinds == {"encoder": "Linear", "predictor": "W8A8Linear"}


def test_w8a8_plans_deterministically():
    m = build_model("tiny", seed=0).eval()
    q = apply_variant(m, resolve_variant("w8a8", m))
    budget = Budget("t", goal_H=2, opt_steps=2, max_iter=2, samples=16, topk=4)
    rng = np.random.default_rng(0)
    specs = [EpisodeSpec.wall(rng.uniform(5, 25, 2), rng.uniform(40, 60, 2), 32, 30, episode_noise_seed("w", 0, e))
             for e in range(2)]
    r1 = plan_episodes(q, specs, budget)
    r2 = plan_episodes(q, specs, budget)
    assert len(r1) == 2 and all(r.forward_passes > 0 and r.mpc_iters >= 1 for r in r1)
    assert [r.final_state for r in r1] == [r.final_state for r in r2]
    assert all(np.isfinite(r.signals["div_visual_emb"]) for r in r1)
