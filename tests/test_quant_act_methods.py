"""SmoothQuant and OMSE: the transform keeps the function, the clipping lowers the error, the variants
build, pack and load like any other."""

from __future__ import annotations

import pytest
import torch

from mbq.errors import ConfigError
from mbq.quant import apply_variant, load_artifact, resolve_variant, write_artifact
from mbq.quant.activations import ActQuantLinear, fake_quant
from mbq.quant.methods import RTN, dequantize
from mbq.quant.omse import clip_ratios, omse_quantize
from mbq.quant.smoothquant import channel_max, smooth_scales, smoothed_copy, smoothing


@pytest.fixture(scope="module")
def tiny():
    from mbq.model import build_model

    return build_model("tiny", seed=0).eval()


def test_smooth_scales_follow_the_formula():
    x_max = torch.tensor([4.0, 0.0, 1.0, 9.0])
    w = torch.tensor([[1.0, 2.0, 0.0, -4.0], [-2.0, 1.0, 0.0, 1.0]])
    s = smooth_scales(x_max, w, 0.5)
    assert torch.allclose(s, torch.tensor([(4 / 2) ** 0.5, 1.0, 1.0, (9 / 4) ** 0.5]))
    assert torch.allclose(smooth_scales(x_max, w, 1.0)[0], torch.tensor(4.0))


@pytest.mark.parametrize("alpha", [0.5, 0.8])
def test_smoothquant_transform_keeps_the_unquantized_model_outputs(tiny, alpha):
    from mbq.quant.calib import CalibRecipe, collect, encode_calib, rollout_calib

    data = collect(tiny, CalibRecipe(2, 0))
    names = [n for n in resolve_variant("e8a8p8a8_sq", tiny).bitmap]
    over = smoothing(tiny, channel_max(tiny, data, names), alpha)
    assert any(k.endswith("norm1.weight") for k in over) and any(k.endswith("to_qkv.weight") for k in over)
    sm = smoothed_copy(tiny, over)
    assert not torch.equal(sm.state_dict()["encoder.blocks.0.norm1.weight"], tiny.state_dict()["encoder.blocks.0.norm1.weight"])
    z0, z1 = encode_calib(tiny, data), encode_calib(sm, data)
    assert torch.allclose(z1.visual, z0.visual, atol=1e-5, rtol=0)
    r0, r1 = rollout_calib(tiny, data, z0), rollout_calib(sm, data, z1)
    assert torch.allclose(r1.visual, r0.visual, atol=1e-5, rtol=0)


def test_smoothquant_flattens_the_activation_ranges_it_quantizes(tiny):
    """On the layers it smooths, the per-channel max |x| after migration is far more even."""
    from mbq.quant.calib import CalibRecipe, collect

    data = collect(tiny, CalibRecipe(2, 0))
    name = "encoder.blocks.0.attn.qkv"
    before = channel_max(tiny, data, [name])[name]
    sm = smoothed_copy(tiny, smoothing(tiny, {name: before}, 0.5))
    after = channel_max(sm, data, [name])[name]
    assert after.max() / after.clamp(min=1e-6).min() < before.max() / before.clamp(min=1e-6).min()


def test_omse_weight_clipping_beats_min_max_on_a_heavy_tailed_tensor():
    torch.manual_seed(0)
    w = torch.distributions.StudentT(torch.tensor(3.0)).sample((32, 256)).to(torch.float32)
    for bits in (3, 4):
        e_mm = float(((w - dequantize(RTN().quantize(w, bits, {}))) ** 2).sum())
        e_om = float(((w - dequantize(omse_quantize(w, bits))) ** 2).sum())
        assert e_om < 0.85 * e_mm, (bits, e_om, e_mm)  # measured: 0.53 (3 bits), 0.75 (4 bits)
    # a row with no outlier gains nothing to speak of, and never loses (ratio 1 is on the grid)
    flat = torch.linspace(-1, 1, 256).repeat(4, 1)
    assert float(((flat - dequantize(omse_quantize(flat, 4))) ** 2).sum()) <= \
        float(((flat - dequantize(RTN().quantize(flat, 4, {}))) ** 2).sum())


def test_omse_activation_clipping_beats_min_max_on_a_heavy_tailed_tensor():
    torch.manual_seed(1)
    x = torch.distributions.StudentT(torch.tensor(3.0)).sample((64, 512)).to(torch.float32)
    ratios = clip_ratios(40)
    assert ratios[0] == 1.0
    for per, scale, most in (("tensor", float(x.abs().max()), 0.3), ("token", None, 0.8)):
        errs = [float(((x - fake_quant(x, 4, per, scale=scale, clip=r)) ** 2).sum()) for r in ratios]
        assert min(errs) < most * errs[0], per  # errs[0]: clip 1, the min-max range; measured 0.18, 0.68


def test_omse_variant_chooses_clipping_from_its_recipe_and_loads_it_back(tiny, tmp_path):
    rv = resolve_variant("w4a4_omse_static", tiny)
    assert "calib_seed" in rv.identity_json()
    q = apply_variant(tiny, rv)
    clips = {n: m.act_clip for n, m in q.named_modules() if isinstance(m, ActQuantLinear)}
    assert any(c < 1.0 for c in clips.values())
    write_artifact(tiny, rv, tmp_path / "a")
    back = load_artifact(tmp_path / "a", tiny)
    assert {n: m.act_clip for n, m in back.named_modules() if isinstance(m, ActQuantLinear)} == clips
    sq, sb = q.state_dict(), back.state_dict()
    assert all(torch.equal(sq[k], sb[k]) for k in sq)


def test_smoothquant_variant_packs_and_loads_bit_exactly(tiny, tmp_path):
    rv = resolve_variant("e8a8p8a8_sq", tiny)
    q = apply_variant(tiny, rv)
    write_artifact(tiny, rv, tmp_path / "a")
    back = load_artifact(tmp_path / "a", tiny)
    sq, sb = q.state_dict(), back.state_dict()
    assert sq.keys() == sb.keys() and all(torch.equal(sq[k], sb[k]) for k in sq)
    assert not torch.equal(sq["encoder.blocks.0.norm1.weight"], tiny.state_dict()["encoder.blocks.0.norm1.weight"])
    # activation-only smoothing (float weights) keeps its smoothed float weights
    ao = apply_variant(tiny, resolve_variant("e32a8p32a8_sq", tiny)).state_dict()
    assert not torch.equal(ao["encoder.blocks.0.attn.qkv.weight"], tiny.state_dict()["encoder.blocks.0.attn.qkv.weight"])


def test_method_options_are_checked(tiny):
    from mbq.quant.variants import parse_bitmap_text, resolve_bitmap

    for bad in ('[method]\nname = "smoothquant"\nalpha = 1.5\n', '[method]\nname = "omse"\ngrid = 0\n'):
        with pytest.raises(ConfigError):
            resolve_bitmap(parse_bitmap_text("default = 8\n" + bad, "toml", "f"), tiny)
    a = resolve_bitmap(parse_bitmap_text('default = 8\n[method]\nname = "smoothquant"\nalpha = 0.7\n'
                                         '[act_bits]\n"*" = 8\n', "toml", "f"), tiny)
    assert a.content_hash != resolve_variant("e8a8p8a8_sq", tiny).content_hash


def test_omniquant_clipping_lowers_the_calibration_loss_it_trains_on():
    from mbq.quant.awq import rtn_clipped
    from mbq.quant.calib import LayerStats
    from mbq.quant.omniquant import THETA_INIT, lwc_loss, lwc_quantize, lwc_train

    g = torch.Generator().manual_seed(0)
    w = torch.randn((16, 48), generator=g)
    w[:, 0] *= 8  # outlier columns the range has to cover
    x = torch.randn((400, 48), generator=g) * torch.linspace(0.2, 2.0, 48)
    st = LayerStats.of(x)
    for sym in (True, False):
        ratio, losses = lwc_train(w, st, 3, symmetric=sym, steps=60)
        start = float(lwc_loss(w, torch.sigmoid(torch.full((16,), THETA_INIT)), st, 3, None, sym))
        assert losses[0] == pytest.approx(start) and losses[-1] < 0.9 * start, (sym, losses[0], losses[-1])
        rtn = float(lwc_loss(w, torch.ones(16), st, 3, None, sym))
        assert losses[-1] < rtn
        # the stored codes are RTN's form at the learned ratios, with the loss the training reports
        qw = lwc_quantize(w, st, 3, symmetric=sym, steps=60)
        d = (w - dequantize(qw)).double()
        assert float(((d @ st.H) * d).sum() / st.n) == pytest.approx(losses[-1], rel=1e-6)
        assert torch.equal(qw.codes, rtn_clipped(w, 3, None, sym, ratio).codes)


def test_omniquant_variant_is_deterministic_and_loads_bit_exactly(tiny, tmp_path):
    rv = resolve_variant("w4a8_omni", tiny)
    assert rv.method == "omniquant"
    q = apply_variant(tiny, rv)
    again = apply_variant(tiny, rv).state_dict()
    sq = q.state_dict()
    assert all(torch.equal(again[k], sq[k]) for k in sq)
    write_artifact(tiny, rv, tmp_path / "a")
    sb = load_artifact(tmp_path / "a", tiny).state_dict()
    assert all(torch.equal(sq[k], sb[k]) for k in sq)
    assert not torch.equal(sq["encoder.blocks.0.mlp.fc1.weight"],
                           apply_variant(tiny, resolve_variant("w4a8", tiny)).state_dict()["encoder.blocks.0.mlp.fc1.weight"])
