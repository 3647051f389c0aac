"""GPTQ, AWQ and HQQ against naive references; calibration recipes in the variant identity; packing."""

from __future__ import annotations

import pytest
import torch

from mbq.errors import ConfigError, UnknownNameError
from mbq.quant import apply_variant, dequantize, get_method, load_artifact, resolve_variant, size_report, write_artifact
from mbq.quant.awq import awq_quantize, rtn_clipped, scales_for
from mbq.quant.calib import LayerStats
from mbq.quant.gptq import gptq_quantize, quantize_column, scale_zero
from mbq.quant.hqq import hqq_quantize
from mbq.quant.methods import RTN
from mbq.quant.variants import parse_bitmap_text, resolve_bitmap


def _layer(o: int = 24, i: int = 40, n: int = 600, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    w = torch.randn((o, i), generator=g)
    mix = torch.randn((i, i), generator=g) / i**0.5 + torch.eye(i)
    x = torch.randn((n, i), generator=g) @ mix * torch.linspace(0.2, 3.0, i)  # correlated, uneven features
    return w, x


def _out_err(x: torch.Tensor, w: torch.Tensor, wq: torch.Tensor) -> float:
    return float(((x.double() @ (w.double() - wq.double()).T) ** 2).sum())


def naive_gptq(w: torch.Tensor, x: torch.Tensor, bits: int, damp: float, order: torch.Tensor) -> torch.Tensor:
    """Optimal Brain Quantization column by column with the explicit inverse of the remaining H
    (no Cholesky), per-channel symmetric scales of the original rows: the reference for gptq_quantize."""
    W = w.double().clone()
    H = x.double().T @ x.double()
    H += damp * torch.diagonal(H).mean() * torch.eye(H.shape[0], dtype=torch.float64)
    Hinv = torch.linalg.inv(H)
    s, _ = scale_zero(w, bits, True)
    codes = torch.empty_like(W)
    remaining = list(order.tolist())
    while remaining:
        c = remaining.pop(0)
        q, deq = quantize_column(W[:, c], s.double(), None, bits)
        codes[:, c] = q
        err = (W[:, c] - deq) / Hinv[c, c]
        for j in remaining:
            W[:, j] -= err * Hinv[c, j]
        Hinv = Hinv - torch.outer(Hinv[:, c], Hinv[c, :]) / Hinv[c, c]
    return codes.to(torch.uint8)


@pytest.mark.parametrize("act_order", [False, True])
def test_gptq_matches_naive_obq_reference(act_order):
    w, x = _layer()
    st = LayerStats.of(x)
    qw = gptq_quantize(w, st, 3, damp=0.01, act_order=act_order)
    order = torch.argsort(torch.diagonal(st.H), descending=True, stable=True) if act_order else torch.arange(w.shape[1])
    ref = naive_gptq(w, x, 3, 0.01, order)
    assert (qw.codes != ref).float().mean() < 0.002  # identical up to rare float ties
    assert torch.equal(qw.scales, RTN().quantize(w, 3, {}).scales)  # per-channel scales are RTN's


@pytest.mark.parametrize("bits", [2, 3, 4, 8])
@pytest.mark.parametrize("opts", [{}, {"group_size": 32}, {"symmetric": False}, {"act_order": True, "group_size": 32}])
def test_gptq_output_error_not_above_rtn(bits, opts):
    w, x = _layer(i=72)
    st = LayerStats.of(x)
    rtn = RTN().quantize(w, bits, {k: v for k, v in opts.items() if k != "act_order"})
    g = gptq_quantize(w, st, bits, group_size=opts.get("group_size"), symmetric=opts.get("symmetric", True),
                      act_order=opts.get("act_order", False))
    e_rtn, e_g = _out_err(x, w, dequantize(rtn)), _out_err(x, w, dequantize(g))
    assert e_g <= e_rtn
    if bits <= 4:
        assert e_g < 0.9 * e_rtn  # a real gain, not equality
    # LayerStats' closed form is the same error
    assert st.output_sq_error(w, dequantize(g)) == pytest.approx(e_g, rel=1e-9)
    assert int(g.codes.max()) < 2**bits and g.codes.dtype == torch.uint8


def test_awq_scale_search_as_specified():
    w, x = _layer()
    st = LayerStats.of(x)
    res = awq_quantize(w, st, 3, grid=10, clip=False)
    xm = x.abs().mean(dim=0)
    naive = []
    for k in range(11):
        s = xm.clamp(min=1e-4) ** (k / 10)
        s = (s / torch.sqrt(s.max() * s.min())).clamp(min=1e-4)
        wd = dequantize(RTN().quantize(w * s, 3, {})) / s
        naive.append(_out_err(x, w, wd))
    assert res.errors == pytest.approx(naive, rel=1e-6)
    best = min(range(11), key=lambda k: naive[k])
    assert res.alpha == best / 10
    assert torch.allclose(res.s, scales_for(xm, best / 10))
    assert naive[0] == pytest.approx(_out_err(x, w, dequantize(RTN().quantize(w, 3, {}))), rel=1e-9)
    assert min(naive) < naive[0]  # the uneven features make scaling pay off


def test_awq_clip_never_worse_and_rtn_at_ratio_one():
    w, x = _layer()
    st = LayerStats.of(x)
    assert torch.equal(rtn_clipped(w, 4, 32, True).codes, RTN().quantize(w, 4, {"group_size": 32}).codes)
    clipped = awq_quantize(w, st, 2, search_scale=False, clip=True).qweight
    assert _out_err(x, w, dequantize(clipped)) <= _out_err(x, w, dequantize(RTN().quantize(w, 2, {})))


@pytest.mark.parametrize("opts", [{}, {"group_size": 32}, {"symmetric": False}])
def test_hqq_objective_non_increasing_and_below_rtn(opts):
    g = torch.Generator().manual_seed(3)
    w = torch.randn((32, 64), generator=g) ** 3  # heavy-tailed
    res = hqq_quantize(w, 3, group_size=opts.get("group_size"), symmetric=opts.get("symmetric", True), iters=30)
    obj = res.objective
    assert all(b <= a for a, b in zip(obj, obj[1:]))
    assert obj[-1] < obj[0]  # strictly better than RTN's start under phi
    rtn = RTN().quantize(w, 3, opts)
    phi = lambda q: float((w - dequantize(q)).abs().pow(0.7).sum())  # noqa: E731
    assert obj[0] == pytest.approx(phi(rtn), rel=1e-5)
    assert obj[-1] == pytest.approx(phi(res.qweight), rel=1e-5)


def test_method_options_and_names():
    with pytest.raises(ConfigError):
        get_method("gptq").canonical_options({"calib_episodes": 0})
    with pytest.raises(ConfigError):
        get_method("awq").canonical_options({"nope": 1})
    with pytest.raises(ConfigError):
        get_method("hqq").canonical_options({"p": 2.0})
    with pytest.raises(UnknownNameError):
        from mbq.quant.variants import parse_variant_name

        parse_variant_name("fp32_gptq")


def test_rtn_hashes_pinned():
    """Calibrated methods must not change any existing variant's identity."""
    from mbq.model import build_model

    m = build_model("tiny", device="meta")
    pinned = {
        "uniform_int4": "6d03875866ea6800be83dd37fd71fdbfec09ecabe2539a30eff24551391c24c3",
        "mixed_int4": "52c40f66979c9dd829bbc6a1272e5862e8e6e0a69cc0817bcbb990111b739bc4",
        "e6p4": "bf6a086540cd55eb97ed2c6e3daa2da255013a26bdab465018a07f2f53f9337e",
        "uniform_int4_asym_g32": "d3a5a6d205a4ec7610a47ffd1d8612bb5033ec33fca912288fe56cbb0730c1dc",
        "ret50_tail": "211ea6dfb4a3398df917cf8eff6854882850e0bad7d158f9dd08edff662b77a4",
        "fp16": "f499f0284a0e46d1d5d4bd044c2afe3a039f43889d2112d2946ffc94042429bd",
        "w8a8": "0ce315bbf4efeb766f94f872d36c5ed35710d651ee44f5c7ea1245469412f933",
    }
    assert {n: resolve_variant(n, m).content_hash for n in pinned} == pinned


def test_calibration_recipe_is_part_of_identity():
    from mbq.model import build_model

    m = build_model("tiny", device="meta")
    a = resolve_variant("uniform_int4_gptq", m)
    assert a.method == "gptq" and a.options["calib_episodes"] == 8 and a.options["calib_seed"] == 0
    text = 'default = 4\n[method]\nname = "gptq"\ncalib_episodes = %d\ncalib_seed = %d\n'
    same = resolve_bitmap(parse_bitmap_text(text % (8, 0), "toml"), m)
    other_n = resolve_bitmap(parse_bitmap_text(text % (4, 0), "toml"), m)
    other_s = resolve_bitmap(parse_bitmap_text(text % (8, 1), "toml"), m)
    assert same.content_hash == a.content_hash
    assert len({a.content_hash, other_n.content_hash, other_s.content_hash,
                resolve_variant("uniform_int4", m).content_hash}) == 4
    assert size_report(m, a).paper_bytes == size_report(m, resolve_variant("uniform_int4", m)).paper_bytes


@pytest.fixture(scope="module")
def tiny_model():
    from mbq.model import build_model

    return build_model("tiny", seed=0).eval()


@pytest.mark.parametrize("name", ["uniform_int4_gptq", "e4p3_awq_g32", "uniform_int3_hqq_asym", "mixed_int4_gptq_asym"])
def test_calibrated_variant_packs_and_loads_bit_exactly(tiny_model, tmp_path, name):
    rv = resolve_variant(name, tiny_model)
    q = apply_variant(tiny_model, rv)
    info = write_artifact(tiny_model, rv, tmp_path / "a")
    back = load_artifact(tmp_path / "a", tiny_model)
    sq, sb = q.state_dict(), back.state_dict()
    assert sq.keys() == sb.keys()
    for k in sq:
        assert torch.equal(sq[k], sb[k]), k
    # same size as the RTN variant of the same bit map (same stored form)
    rtn = resolve_variant(name.replace("_gptq", "").replace("_awq", "").replace("_hqq", ""), tiny_model)
    assert info.sizes.paper_bytes == size_report(tiny_model, rtn).paper_bytes
    # deterministic: the same recipe gives the same weights again
    again = apply_variant(tiny_model, rv).state_dict()
    assert all(torch.equal(again[k], sq[k]) for k in sq)
    if "awq" in name:  # the input scales went into the LayerNorms, which the artifact stores
        base = tiny_model.state_dict()
        assert not torch.equal(sq["encoder.blocks.0.norm1.weight"], base["encoder.blocks.0.norm1.weight"])


def test_gptq_model_beats_rtn_on_calibration_latents(tiny_model):
    """Model level: the sequential GPTQ model's encoder output on its calibration frames is closer to
    the full-precision one than RTN's at the same widths."""
    from mbq.quant.calib import CalibRecipe, collect, encode_calib

    data = collect(tiny_model, CalibRecipe())
    ref = encode_calib(tiny_model, data).visual
    err = {}
    for n in ("uniform_int3", "uniform_int3_gptq"):
        z = encode_calib(apply_variant(tiny_model, resolve_variant(n, tiny_model)), data).visual
        err[n] = float((z - ref).pow(2).mean())
    assert err["uniform_int3_gptq"] < err["uniform_int3"]
