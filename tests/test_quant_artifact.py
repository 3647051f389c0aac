"""Packed artifacts: bit-identical to in-memory quantize-dequantize, integrity-checked, real sizes."""

from __future__ import annotations

import json

import pytest
import torch

from mbq.errors import ConfigError, IntegrityError
from mbq.quant import apply_variant, load_artifact, resolve_variant, size_report, write_artifact
from mbq.quant.artifact import JSON_FILE, WEIGHTS_FILE
from helpers.quant_synth import SynthWorld

VARIANTS = ["fp32", "fp16", "uniform_int2", "uniform_int3", "uniform_int5", "uniform_int6", "uniform_int7",
            "mixed_int8", "e16p4", "ret50_tail", "uniform_int4_g32", "uniform_int3_asym", "mixed_int6_asym_g64"]


@pytest.fixture(scope="module")
def model():
    return SynthWorld(d=13, blocks=4, pred_layers=2, seed=3)


def same_state(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(
        sa[k].dtype == sb[k].dtype and torch.equal(sa[k].view(torch.uint8) if sa[k].is_floating_point() else sa[k],
                                                   sb[k].view(torch.uint8) if sb[k].is_floating_point() else sb[k])
        for k in sa
    )


@pytest.mark.parametrize("name", VARIANTS)
def test_load_is_bit_identical_to_apply(tmp_path, model, name):
    rv = resolve_variant(name, model)
    info = write_artifact(model, rv, tmp_path / "a")
    loaded = load_artifact(tmp_path / "a", model)
    applied = apply_variant(model, rv)
    assert same_state(loaded, applied)
    assert info.disk_bytes == info.weights_path.stat().st_size + info.json_path.stat().st_size
    rep = size_report(model, rv)
    # the file is the exact payload plus only the safetensors header
    assert 0 < info.weights_bytes - rep.payload_bytes < 64 * 1024
    assert json.loads(info.json_path.read_text())["variant"]["content_hash"] == rv.content_hash


def test_apply_really_quantizes_and_leaves_the_original(model):
    before = {k: v.clone() for k, v in model.state_dict().items()}
    q = apply_variant(model, resolve_variant("uniform_int3", model))
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    w = q.encoder.blocks[1].attn.qkv.weight
    assert all(torch.unique(row).numel() <= 7 for row in w)
    assert not torch.equal(w, model.encoder.blocks[1].attn.qkv.weight)
    # what stays fp stays bit-identical
    assert torch.equal(q.decoder[0].weight, model.decoder[0].weight)
    assert torch.equal(q.encoder.blocks[1].attn.qkv.bias, model.encoder.blocks[1].attn.qkv.bias)


def test_fp16_rounds_everything_through_half(tmp_path, model):
    rv = resolve_variant("fp16", model)
    q = apply_variant(model, rv)
    for k, v in q.state_dict().items():
        assert torch.equal(v, model.state_dict()[k].half().float())
    info = write_artifact(model, rv, tmp_path / "h")
    from safetensors import safe_open

    with safe_open(info.weights_path, "pt") as f:
        assert {f.get_tensor(k).dtype for k in f.keys()} == {torch.float16}
    fp32 = write_artifact(model, resolve_variant("fp32", model), tmp_path / "f")
    assert info.weights_bytes < 0.6 * fp32.weights_bytes


def test_packed_is_smaller_than_fp32(tmp_path):
    m = SynthWorld(d=32, blocks=2, pred_layers=1)  # larger layers so the header does not dominate
    a = write_artifact(m, resolve_variant("uniform_int3", m), tmp_path / "q")
    f = write_artifact(m, resolve_variant("fp32", m), tmp_path / "f")
    assert a.weights_bytes < 0.5 * f.weights_bytes


def test_tampered_and_truncated(tmp_path, model):
    rv = resolve_variant("uniform_int4", model)
    info = write_artifact(model, rv, tmp_path / "a")
    blob = bytearray(info.weights_path.read_bytes())
    blob[-3] ^= 1
    info.weights_path.write_bytes(bytes(blob))
    with pytest.raises(IntegrityError, match="sha256"):
        load_artifact(tmp_path / "a", model)
    info.weights_path.write_bytes(bytes(blob[: len(blob) // 2]))
    with pytest.raises(IntegrityError):
        load_artifact(tmp_path / "a", model)
    info.weights_path.unlink()
    with pytest.raises(IntegrityError, match="missing"):
        load_artifact(tmp_path / "a", model)


def test_tampered_json_variant(tmp_path, model):
    rv = resolve_variant("uniform_int4", model)
    info = write_artifact(model, rv, tmp_path / "a")
    doc = json.loads(info.json_path.read_text())
    doc["variant"]["bitmap"]["encoder.blocks.0.mlp.fc1"] = 8
    info.json_path.write_text(json.dumps(doc))
    with pytest.raises(IntegrityError):
        load_artifact(tmp_path / "a", model)


def test_wrong_template_is_refused(tmp_path, model):
    write_artifact(model, resolve_variant("uniform_int4", model), tmp_path / "a")
    with pytest.raises((ConfigError, IntegrityError)):
        load_artifact(tmp_path / "a", SynthWorld(d=13, blocks=2, pred_layers=2))


def test_shared_parameters_are_stored_once(tmp_path):
    m = SynthWorld(blocks=1, pred_layers=1)
    m.decoder.alias = m.encoder.cls_token
    info = write_artifact(m, resolve_variant("uniform_int4", m), tmp_path / "a")
    doc = json.loads((tmp_path / "a" / JSON_FILE).read_text())
    assert doc["aliases"] == {"decoder.alias": "encoder.cls_token"}
    loaded = load_artifact(tmp_path / "a", m)
    assert torch.equal(loaded.decoder.alias, m.encoder.cls_token)
    assert (tmp_path / "a" / WEIGHTS_FILE).exists() and info.weights_bytes > 0


def test_real_model_plugs_into_rollout(tmp_path):
    mm = pytest.importorskip("mbq.model")
    net = mm.build_model("tiny", seed=0).eval()
    rv = resolve_variant("e4p3", net)
    q = apply_variant(net, rv)
    write_artifact(net, rv, tmp_path / "t")
    loaded = load_artifact(tmp_path / "t", net)
    assert same_state(q, loaded)
    imgs = torch.zeros(2, net.img_size, net.img_size, 3, dtype=torch.uint8)
    z = q.encode(imgs, torch.full((2, 2), 30.0))
    out = q.rollout(z, torch.zeros(2, 3, net.frameskip * net.action_dim))
    ref = net.rollout(net.encode(imgs, torch.full((2, 2), 30.0)), torch.zeros(2, 3, net.frameskip * net.action_dim))
    assert out.visual.shape == ref.visual.shape and torch.isfinite(out.visual).all()
    assert not torch.equal(out.visual, ref.visual)  # quantization changed the predictions


def test_variant_of_another_model_is_refused(model):
    other = SynthWorld(d=13, blocks=5, pred_layers=2)
    rv = resolve_variant("uniform_int4", other)
    with pytest.raises(ConfigError, match="another model"):
        apply_variant(model, rv)
    with pytest.raises(ConfigError, match="another model"):
        size_report(model, rv)


def test_a_new_method_plugs_in(tmp_path, model):
    """A further method registers by name; bit maps select it, storage and loading need no change."""
    from mbq.quant.methods import METHODS, RTN, register_method

    class HalfRangeRTN(RTN):
        """RTN with its scale computed from half the row range (a toy 'clipping' method)."""

        name = "test-halfrange"

        def quantize(self, weight, bits, options, *, calib=None):
            seen.append(calib)
            return super().quantize(torch.clamp(weight, -0.5 * weight.abs().amax(), 0.5 * weight.abs().amax()),
                                    bits, options)

    seen: list = []
    register_method(HalfRangeRTN())
    try:
        bm = tmp_path / "m.toml"
        bm.write_text('default = 4\n[method]\nname = "test-halfrange"\n')
        rv = resolve_variant(bm, model)
        assert rv.method == "test-halfrange"
        assert rv.content_hash != resolve_variant("uniform_int4", model).content_hash
        write_artifact(model, rv, tmp_path / "a", calib={"encoder.blocks.0.attn.qkv": "stats"})
        assert "stats" in seen
        assert same_state(load_artifact(tmp_path / "a", model), apply_variant(model, rv))
        assert not same_state(apply_variant(model, rv), apply_variant(model, resolve_variant("uniform_int4", model)))
    finally:
        METHODS.pop("test-halfrange", None)
