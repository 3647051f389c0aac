"""Activation widths: fake quantization against its formulas, variants and identity, static calibration,
the artifact, and `mbq quantize` / `mbq plan` of activation variants on the tiny model."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mbq.cli import app
from mbq.errors import ConfigError, UnknownNameError
from mbq.quant import apply_variant, load_artifact, resolve_variant, size_report, write_artifact
from mbq.quant.activations import ActQuantLinear, fake_quant
from mbq.quant.variants import list_act_variant_names, parse_bitmap_text, resolve_bitmap

runner = CliRunner()


def naive_fake_quant(x: np.ndarray, bits: int, per: str) -> np.ndarray:
    """The module docstring's formula, element by element in float32 (np.rint: half to even)."""
    qmax = np.float32(2 ** (bits - 1) - 1)
    x = x.astype(np.float32)
    out = np.empty_like(x)
    rows = x.reshape(-1, x.shape[-1]) if per == "token" else x.reshape(x.shape[0], -1)
    res = out.reshape(rows.shape)
    for r in range(rows.shape[0]):
        a = np.float32(max(np.abs(rows[r]).max(), np.float32(1e-8)))
        for k in range(rows.shape[1]):
            q = np.clip(np.rint(rows[r, k] * (qmax / a)), -qmax, qmax)
            res[r, k] = q * (a / qmax)
    return out


@pytest.mark.parametrize("bits", [4, 6, 8, 16])
@pytest.mark.parametrize("per", ["token", "tensor"])
def test_fake_quant_matches_its_formula_with_zero_rows(bits, per):
    g = torch.Generator().manual_seed(bits)
    x = torch.randn((3, 5, 7), generator=g) * torch.linspace(0.1, 4.0, 7)
    x[1, 2] = 0.0  # an all-zero token
    x[2] = 0.0  # an all-zero example
    got = fake_quant(x, bits, per)
    want = naive_fake_quant(x.numpy(), bits, per)
    assert np.array_equal(got.numpy(), want)
    assert torch.all(got[2] == 0) and torch.all(got[1, 2] == 0)
    # at most 2^bits - 1 levels per range, error within half a step, idempotent
    rng = x.abs().amax(dim=-1, keepdim=True) if per == "token" else x.abs().amax(dim=(1, 2), keepdim=True)
    step = rng / (2 ** (bits - 1) - 1)
    assert torch.all((got - x).abs() <= step / 2 + 1e-6)
    assert torch.equal(fake_quant(got, bits, per), got)
    if bits <= 6:
        assert len(torch.unique(got[0, 0])) <= 2**bits - 1


def test_fake_quant_ties_round_half_to_even():
    # 4 bits: qmax 7; a row whose max |x| is 7 has step 1, so x.5 values are exact ties
    x = torch.tensor([[7.0, 0.5, 1.5, 2.5, -0.5, -1.5, -2.5, 3.5]])
    assert fake_quant(x, 4, "token").tolist() == [[7.0, 0.0, 2.0, 2.0, -0.0, -2.0, -2.0, 4.0]]
    # per tensor the range is the whole example's: the same row in a tensor with max 7 rounds the same
    y = torch.stack([torch.tensor([[0.5, 1.5, 2.5, 7.0]]), torch.tensor([[0.5, 1.5, 2.5, 3.0]])])
    got = fake_quant(y, 4, "tensor")
    assert got[0].tolist() == [[0.0, 2.0, 2.0, 7.0]]
    assert not torch.equal(got[1], torch.tensor([[0.0, 2.0, 2.0, 3.0]]))  # its own range (3), not the call's


def test_a_static_scale_clamps_and_rows_do_not_depend_on_their_batch():
    x = torch.tensor([[1.0, -3.0, 10.0]])
    assert fake_quant(x, 4, scale=3.5).tolist() == [[1.0, -3.0, 3.5]]  # step 0.5, clamped at the range
    g = torch.Generator().manual_seed(0)
    big = torch.randn((6, 4, 8), generator=g)
    for per in ("token", "tensor"):
        assert torch.equal(fake_quant(big, 5, per)[:2], fake_quant(big[:2], 5, per))


def test_names_mean_what_they_say_and_old_names_keep_their_meaning():
    from mbq.model import build_model

    m = build_model("tiny", seed=0).eval()
    rv = resolve_variant("w4a8", m)
    assert set(rv.bitmap.values()) == {4} and set(rv.act_bits.values()) == {8} and rv.act_bits.keys() == rv.bitmap.keys()
    # not on the report's weight-only ladders (an activation-only variant is not 'full' precision)
    assert rv.family == "custom" and resolve_variant("e32a8p32a8", m).family == "custom"
    split = resolve_variant("e8a8p4", m)
    assert split.act_label("encoder") == "int8" and split.act_label("predictor") == "float"
    assert {b for n, b in split.bitmap.items() if n.startswith("predictor.")} == {4}
    assert resolve_variant("e8a8p4a8", m).act_label("predictor") == "int8"
    assert resolve_variant("w8a8", m).method == "w8a8" and not resolve_variant("w8a8", m).act_bits
    assert resolve_variant("w8a8", m).act_label("encoder") == "int8"  # its own int8 activations are shown
    general = resolve_variant("e8a8p8a8_tensor", m)
    assert general.method == "rtn" and general.act_options["granularity"] == "tensor"
    static = resolve_variant("w4a8_static", m)
    assert dict(static.act_options) == {"granularity": "tensor", "mode": "static", "calib_episodes": 8, "calib_seed": 0}
    # sizes do not depend on activation widths
    assert size_report(m, rv).paper_bytes == size_report(m, resolve_variant("uniform_int4", m)).paper_bytes
    hashes = {resolve_variant(n, m).content_hash for n in ["w4a8", "w4a8_tensor", "w4a8_static", "uniform_int4",
                                                          "w4a16", "e8a8p4", "e8p4", "e8a8p4a8"]}
    assert len(hashes) == 8
    for bad in ["w4a3", "w4a17", "w9a8", "uniform_int4_static", "w4a8_tensor_static", "fp32_tensor", "e8p4_static", "w8a8_tensor", "w8a8_sq"]:
        with pytest.raises(UnknownNameError):
            resolve_variant(bad, m)


def test_activation_widths_enter_the_identity_only_when_set():
    from mbq.model import build_model

    m = build_model("tiny", seed=0).eval()
    base = resolve_variant("uniform_int4", m)
    assert "act" not in base.identity_json() and "act_bits" not in base.to_dict()
    rv = resolve_variant("w4a8", m)
    ident = json.loads(rv.identity_json())
    assert ident["act_options"] == {"granularity": "token", "mode": "dynamic"}  # no recipe where none is used
    assert json.loads(resolve_variant("w4a8_static", m).identity_json())["act_options"]["calib_seed"] == 0
    assert type(rv).from_json(rv.to_json()).content_hash == rv.content_hash
    with pytest.raises(ConfigError):
        type(rv)(name="x", bitmap=dict(rv.bitmap), method="w8a8", act_bits={n: 8 for n in rv.bitmap if rv.bitmap[n] == 4})


# content hashes of the shipped activation names on the default model (new names: pinned so they never drift)
ACT_HASHES = {
    "w8a6": "6f6c2ad051ae491da70b835b87970a47014565147e2e5235e1ee60bbd5ee91fa",
    "w8a4": "b628e6d6b27fdb7002c3b158feb02ebb7792db877143851aed3e8908e17463f9",
    "w4a8": "8dc482a0786f7894e4d797c10efc85ccc17c182a397a187c410bc12865fc522c",
    "w4a16": "b0fe01e537c355c293bc4fd08d26a0559e3c731d1cb6cc7e437d3a8541aec60e",
    "e8a8p4": "3ee69fa428477d24999212e2b040933b2ae252d6da67562ac377764b2b35255e",
    "e4p4a8": "ee1357a7e9db2b9e22d04c707074179b67422cc7490734a3d88f8089747c578b",
    "e8a8p4a8": "c1c4a49f242c3062c3820f852b467f8e44f62448fca6daa253e5595a6a03f2c3",
}


def test_shipped_activation_names_keep_their_hashes_on_the_default_model():
    from mbq.model import load_model

    m = load_model("default")
    assert {n: resolve_variant(n, m).content_hash for n in list_act_variant_names()} == ACT_HASHES


def test_bitmap_file_with_activation_widths_round_trips():
    from mbq.model import build_model
    from mbq.quant.variants import bitmap_file_text

    m = build_model("tiny", seed=0).eval()
    text = """
default = 4
[bits]
"encoder.*" = 8
[act_bits]
"predictor.*" = 6
"encoder.blocks.0.*" = 8
[activations]
granularity = "tensor"
"""
    rv = resolve_bitmap(parse_bitmap_text(text, "toml", "f"), m)
    assert {b for n, b in rv.act_bits.items() if n.startswith("predictor.")} == {6}
    assert all(not n.startswith("encoder.blocks.1.") for n in rv.act_bits)
    again = resolve_bitmap(parse_bitmap_text(bitmap_file_text(rv), "toml", "f"), m)
    assert again.content_hash == rv.content_hash
    for bad in ['[act_bits]\n"predictor.*" = 3\n', '[act_bits]\n"nothing.*" = 8\n',
                '[activations]\nmode = "static"\n[act_bits]\n"predictor.*" = 8\n']:
        with pytest.raises(ConfigError):
            resolve_bitmap(parse_bitmap_text(bad, "toml", "f"), m)


def test_the_model_fake_quantizes_its_linear_inputs():
    from mbq.model import build_model
    from mbq.quant.calib import CalibRecipe, collect, encode_calib

    m = build_model("tiny", seed=0).eval()
    w4 = apply_variant(m, resolve_variant("uniform_int4", m))
    qa = apply_variant(m, resolve_variant("w4a4", m))
    layers = [mod for mod in qa.modules() if isinstance(mod, ActQuantLinear)]
    assert len(layers) == len(resolve_variant("w4a4", m).bitmap)
    from mbq.kernels import kernel_path

    assert f"{len(layers)} Linear inputs fake-quantized at 4 bits" in kernel_path(qa)
    assert "fake-quantized" not in kernel_path(w4)
    data = collect(m, CalibRecipe(1, 0))
    z_w, z_a = encode_calib(w4, data).visual, encode_calib(qa, data).visual
    assert not torch.equal(z_w, z_a)
    # the same weights: w4a16 is much closer to weight-only than w4a4
    z16 = encode_calib(apply_variant(m, resolve_variant("w4a16", m)), data).visual
    assert (z16 - z_w).abs().max() < (z_a - z_w).abs().max() / 10


def test_static_variant_is_reproducible_bit_for_bit_from_its_recipe(tmp_path):
    from mbq.model import build_model
    from mbq.quant.calib import with_recipe  # noqa: F401  (the weight recipe is another thing)

    m = build_model("tiny", seed=0).eval()
    rv = resolve_variant("w4a8_static", m)
    a = apply_variant(m, rv)
    b = apply_variant(build_model("tiny", seed=0).eval(), rv)  # a fresh copy of the same weights
    sa = {n: x.act_scale for n, x in a.named_modules() if isinstance(x, ActQuantLinear)}
    sb = {n: x.act_scale for n, x in b.named_modules() if isinstance(x, ActQuantLinear)}
    assert sa == sb and all(v is not None and v > 0 for v in sa.values())
    write_artifact(m, rv, tmp_path / "art")
    back = load_artifact(tmp_path / "art", m)
    assert {n: x.act_scale for n, x in back.named_modules() if isinstance(x, ActQuantLinear)} == sa
    # another recipe: another variant, other scales
    other = type(rv).from_json({**rv.to_dict(), "act_options": {**rv.act_options, "calib_seed": 1},
                                "content_hash": ""})
    assert other.content_hash != rv.content_hash
    so = {n: x.act_scale for n, x in apply_variant(m, other).named_modules() if isinstance(x, ActQuantLinear)}
    assert so != sa


def test_activation_quantization_under_the_meta_default_device():
    from mbq.model import build_model

    m = build_model("tiny", seed=0).eval()
    rv = resolve_variant("w4a8_static", m)
    ref = apply_variant(m, rv)
    torch.set_default_device("meta")
    try:
        q = apply_variant(m, rv)
        x = torch.ones((2, 3, 4), device="cpu")
        y = fake_quant(x, 8, "tensor", scale=2.0)
    finally:
        torch.set_default_device(None)
    assert y.device.type == "cpu"
    assert {n: x.act_scale for n, x in q.named_modules() if isinstance(x, ActQuantLinear)} == \
           {n: x.act_scale for n, x in ref.named_modules() if isinstance(x, ActQuantLinear)}


def test_straight_through_gradient_for_the_gradient_planner():
    lin = torch.nn.Linear(4, 3)
    q = ActQuantLinear(lin, 4, "token")
    x = torch.randn(5, 4, requires_grad=True)
    y = q(x)
    assert torch.equal(y.detach(), torch.nn.functional.linear(fake_quant(x.detach(), 4), lin.weight, lin.bias).detach())
    y.sum().backward()
    assert torch.allclose(x.grad, lin.weight.sum(0).expand(5, 4).detach())


BUDGET_TOML = """
[budgets.tiny]
goal_H = 2
opt_steps = 1
max_iter = 1
samples = 16
topk = 4
"""


def test_quantize_and_plan_activation_variants_from_the_cli(tmp_path, monkeypatch):
    from mbq.model import build_model, save_checkpoint

    ckpt = save_checkpoint(build_model("tiny"), tmp_path / "tiny-model")
    (tmp_path / "budgets.toml").write_text(BUDGET_TOML)
    monkeypatch.setenv("MBQ_BUDGETS", str(tmp_path / "budgets.toml"))
    monkeypatch.setenv("MBQ_MODEL", str(ckpt))
    for name in ("w4a8", "e8a8p4a8"):
        r = runner.invoke(app, ["quantize", name])
        assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["variants", "list", "--json", "--model", str(ckpt)])
    assert r.exit_code == 0, r.output
    rows = {v["name"]: v for v in json.loads(r.output)["variants"]}
    assert rows["w4a8"]["encoder_act"] == "int8" and rows["w4a8"]["predictor_act_bits"] == 8
    assert rows["e8a8p4"]["predictor_act"] == "float" and rows["uniform_int4"]["encoder_act"] == "float"
    r = runner.invoke(app, ["plan", "--budget", "tiny", "-v", "w4a8", "-v", "e8a8p4a8", "-v", "w4a8_static",
                            "--seeds", "1", "--episodes", "1"])
    assert r.exit_code == 0, r.output
    assert "3 episodes planned now" in r.output


def test_a_calibration_recipe_applies_to_calibrated_activations_only():
    from mbq.model import build_model
    from mbq.quant.calib import with_recipe

    m = build_model("tiny", seed=0).eval()
    rv = resolve_variant("w4a8_static", m)
    other = with_recipe(rv, episodes=2, seed=3)
    assert other.name == "w4a8_static-calib2-seed3" and dict(other.act_options)["calib_episodes"] == 2
    assert other.content_hash != rv.content_hash and other.options == rv.options
    assert with_recipe(other, episodes=8, seed=0).content_hash == rv.content_hash
    with pytest.raises(ConfigError):
        with_recipe(resolve_variant("w4a8", m), episodes=2)  # dynamic activations: nothing calibrated


def test_sensitivity_measures_activation_widths_per_block_beside_the_weight_widths():
    from mbq.model import build_model
    from mbq.quant.sensitivity import SensitivitySettings, measure_sensitivity, result_from_dict

    m = build_model("tiny", seed=0).eval()
    plain = SensitivitySettings(bits=(4,), problems=1, samples=8, topk=2, units="block", calib_episodes=1)
    assert "act_bits" not in plain.to_dict()  # the registry key of a weight-only measurement is unchanged
    with_act = SensitivitySettings(bits=(4,), problems=1, samples=8, topk=2, units="block", calib_episodes=1,
                                   act_bits=(16, 4))
    assert with_act.act_bits == (4, 16) and with_act.to_dict()["act_bits"] == [4, 16]
    a, b = measure_sensitivity(m, plain), measure_sensitivity(m, with_act)
    assert [r.to_dict() for r in b.rows if r.act_bits is None] == [r.to_dict() for r in a.rows]
    units, widths, vals = b.act_table("latent_err")
    assert widths == [4, 16] and units == b.table("latent_err")[0]
    assert np.all(vals[:, 0] > vals[:, 1]) and np.all(vals[:, 0] > 0)  # 4-bit inputs cost more than 16-bit
    assert all(r.weight_err == 0.0 and r.output_err > 0 for r in b.rows if r.act_bits is not None)
    assert result_from_dict(json.loads(json.dumps(b.to_dict()))).act_table("planning")[1] == [4, 16]
    with pytest.raises(ConfigError):
        SensitivitySettings(act_bits=(3,))


def test_bitops_count_weight_bits_times_activation_bits_times_macs(tmp_path):
    from mbq.model import build_model, save_checkpoint
    from mbq.quant.bitops import bitops, linear_macs
    from mbq.quant.groups import quantizable_linears

    m = build_model("tiny", seed=0).eval()
    macs = linear_macs(m)
    lins = quantizable_linears(m)
    # every call's MACs are rows x I x O: the same number of rows (tokens) through every encoder layer
    rows = {macs[n] // (l.in_features * l.out_features) for n, l in lins.items() if n.startswith("encoder.")}
    assert len(rows) == 1 and rows.pop() > 0 and all(v > 0 for v in macs.values())
    ops = {n: bitops(resolve_variant(n, m), macs)["total"] for n in ["fp32", "uniform_int4", "w4a8", "w8a8", "fp16"]}
    assert ops["fp32"] == 32 * 32 * sum(macs.values())
    assert ops["fp32"] == 8 * ops["uniform_int4"] == 32 * ops["w4a8"] == 16 * ops["w8a8"] == 4 * ops["fp16"]
    split = bitops(resolve_variant("e8a8p4", m), macs)
    enc = sum(v for n, v in macs.items() if n.startswith("encoder."))
    assert split["encoder"] == 8 * 8 * enc and split["predictor"] == 4 * 32 * (sum(macs.values()) - enc)
    ckpt = save_checkpoint(m, tmp_path / "tiny-model")
    r = runner.invoke(app, ["variants", "show", "w4a8", "--model", str(ckpt), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["bitops"]["total"] == ops["w4a8"]


def test_pair_allocation_meets_its_size_and_bitops_budgets():
    from mbq.model import build_model
    from mbq.quant.allocate_pairs import allocate_pairs
    from mbq.quant.bitops import bitops, linear_macs
    from mbq.quant.sensitivity import SensitivitySettings, measure_sensitivity

    m = build_model("tiny", seed=0).eval()
    sens = measure_sensitivity(m, SensitivitySettings(bits=(4, 8, 16), act_bits=(4, 8), problems=1, samples=8,
                                                      topk=2, units="block", calib_episodes=1))
    macs = linear_macs(m)
    fp32 = resolve_variant("fp32", m)
    loose = allocate_pairs(m, sens, macs, size_bytes=size_report(m, fp32).paper_bytes, bitops=bitops(fp32, macs)["total"])
    assert loose.objective == 0.0 and set(loose.unit_pairs.values()) == {(32, None)}
    w8a8 = resolve_variant("e8a8p8a8", m)
    budget_ops, budget_size = bitops(w8a8, macs)["total"], size_report(m, w8a8).paper_bytes
    tight = allocate_pairs(m, sens, macs, size_bytes=budget_size, bitops=budget_ops)
    assert tight.bitops <= budget_ops and tight.paper_bytes <= budget_size
    rv = resolve_bitmap(parse_bitmap_text(tight.bitmap_text(m, "pairs"), "toml", "pairs"), m)
    assert bitops(rv, macs)["total"] == tight.bitops and size_report(m, rv).paper_bytes == tight.paper_bytes
    # no worse than the uniform W8A8 point, which meets both budgets
    w8 = {u: 0.0 for u in tight.unit_pairs}
    for r in sens.rows:
        if r.kind == "block" and (r.act_bits == 8 or (r.act_bits is None and r.bits == 8)):
            w8[r.unit] += r.planning
    assert tight.objective <= sum(w8.values()) + 1e-12
    with pytest.raises(ConfigError):
        allocate_pairs(m, sens, macs, size_bytes=budget_size, bitops=1)


def test_allocate_cli_chooses_weight_and_activation_pairs(tmp_path):
    from mbq.model import build_model, save_checkpoint
    from mbq.quant.bitops import bitops, linear_macs

    m = build_model("tiny", seed=0).eval()
    ckpt = save_checkpoint(m, tmp_path / "tiny-model")
    w8a8 = resolve_variant("e8a8p8a8", m)
    ops = bitops(w8a8, linear_macs(m))["total"]
    mib = size_report(m, w8a8).paper_bytes / 2**20
    args = ["allocate", "--model", str(ckpt), "--size", f"{mib:.6f}", "--bitops", str(ops), "--act-bits", "4,8",
            "--widths", "4,8", "--problems", "1", "--samples", "8", "--calib-episodes", "1", "--json"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    doc = json.loads(r.output[r.output.index("{"):])["allocations"][0]
    assert doc["bitops"] <= ops and doc["paper_bytes"] <= size_report(m, w8a8).paper_bytes
    rv = resolve_variant(doc["file"], m)
    assert rv.act_bits and bitops(rv, linear_macs(m))["total"] == doc["bitops"]
    r = runner.invoke(app, ["allocate", "--model", str(ckpt), "--size", "1", "--bitops", "5"])
    assert r.exit_code == 1 and "--act-bits" in r.output
