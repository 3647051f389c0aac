"""Size accounting in the paper's convention, on the full dinowm shape on the meta device."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch
from torch import nn

from mbq.quant import from_original_name, list_variant_names, resolve_variant, size_report, variant_info
from helpers.quant_synth import SynthWorld

TESTDATA = Path(__file__).resolve().parents[2] / "shared" / "testdata"
if not TESTDATA.exists():  # the shared folder sits beside the checkout
    TESTDATA = Path("/work/shared/testdata")

STUDY = ["fp32", "fp16", "uniform_int8", "uniform_int6", "uniform_int4", "uniform_int3", "mixed_int8",
         "mixed_int6", "mixed_int4", "mixed_int3", "e8p4", "e6p4", "e4p8", "e4p6", "ret50_tail", "ret50_head"]
STUDY += [f"ret{p}_tail" for p in (0, 25, 75, 100)]


@pytest.fixture(scope="module")
def dinowm():
    model_mod = pytest.importorskip("mbq.model")
    return model_mod.build_model("dinowm", device="meta")


def paper_reference(model: nn.Module, bitmap: dict[str, int]) -> float:
    """The convention written out independently: every state-dict value at 4 bytes, except that each
    quantized Linear weight counts round(O*I*b/8) + 4*O bytes."""
    total = 0
    for key, t in model.state_dict().items():
        mod = key.removesuffix(".weight")
        b = bitmap.get(mod) if key.endswith(".weight") else None
        if b is not None and b <= 8:
            o, i = t.shape
            total += round(o * i * b / 8) + 4 * o
        else:
            total += 4 * t.numel()
    return total / 2**20


def test_matches_original_study_sizes(dinowm):
    """The original's reported model_size_mb for each of its variants (its 'fp16' stored fp32)."""
    rows = list(csv.DictReader(open(TESTDATA / "dino-mbquant_mechanistic_metrics.csv")))
    reported = {r["variant"]: float(r["model_size_mb"]) for r in rows}
    assert len(reported) >= 10
    for name, mib in reported.items():
        mbq_name = from_original_name(name)  # the original called its fp32 baseline 'fp16'
        assert (mbq_name == "fp32") == (name == "fp16")
        got = size_report(dinowm, resolve_variant(mbq_name, dinowm)).total_mib
        assert got == pytest.approx(mib, abs=1e-9), name
    assert reported["encfp16_0"] == pytest.approx(68.12, abs=0.005)
    assert reported["encfp16_100"] == pytest.approx(138.84, abs=0.005)


@pytest.mark.parametrize("name", STUDY)
def test_every_study_variant_on_meta(dinowm, name):
    rv = resolve_variant(name, dinowm)
    rep = size_report(dinowm, rv)
    assert rep.numel == 53_736_023  # the whole state dict, every value counted once
    assert all(t.is_meta for t in dinowm.state_dict().values())  # nothing was allocated
    if rv.rest_bits == 32:
        assert rep.total_mib == pytest.approx(paper_reference(dinowm, dict(rv.bitmap)), abs=1e-12)
    # fp groups keep their size; the quantized ones shrink
    fp = size_report(dinowm, resolve_variant("fp32", dinowm))
    assert rep.groups["decoder"].paper_bytes == fp.groups["decoder"].paper_bytes * rv.rest_bits // 32
    assert rep.total_mib <= fp.total_mib
    # the packed payload is at most a byte per layer above the paper's rounding
    assert 0 <= rep.payload_bytes - rep.paper_bytes <= 72


def test_fp16_is_the_true_half_size(dinowm):
    fp32 = size_report(dinowm, resolve_variant("fp32", dinowm))
    fp16 = size_report(dinowm, resolve_variant("fp16", dinowm))
    assert fp32.paper_bytes == 4 * 53_736_023
    assert fp16.paper_bytes == 2 * 53_736_023


def test_group_breakdown(dinowm):
    rep = size_report(dinowm, resolve_variant("mixed_int4", dinowm))
    assert rep.groups["encoder"].paper_bytes == 4 * 22_056_576
    # predictor: 19,857,408 weights at 4 bits + 4 bytes per output row + the rest at 4 bytes
    rows = 6 * (3072 + 404 + 2048 + 404)
    assert rep.groups["predictor"].paper_bytes == 19_857_408 // 2 + 4 * rows + 4 * (19_964_232 - 19_857_408)
    assert rep.groups["predictor"].n_quantized == 24 and rep.groups["encoder"].n_quantized == 0
    assert rep.groups["proprio"].paper_bytes == 4 * 30 and rep.groups["action"].paper_bytes == 4 * 110


def test_variant_info(dinowm):
    info = variant_info(resolve_variant("encfp16_0", dinowm), dinowm)
    assert info.size_mib == pytest.approx(68.12, abs=0.005) and info.retention_pct == 0
    assert "uniform_int4" in info.aliases and info.family == "retention"


def test_shared_tensors_once_and_nonpersistent_buffers_not_counted():
    m = SynthWorld(blocks=2)
    base = size_report(m, resolve_variant("fp32", m)).paper_bytes
    m.decoder.alias = m.encoder.cls_token  # the same Parameter under a second name
    m.register_buffer("scratch", torch.zeros(1000), persistent=False)
    assert size_report(m, resolve_variant("fp32", m)).paper_bytes == base
    m.register_buffer("kept", torch.zeros(10))
    assert size_report(m, resolve_variant("fp32", m)).paper_bytes == base + 40


def test_group_and_asymmetric_accounting():
    m = SynthWorld(blocks=1, pred_layers=1)
    q = size_report(m, resolve_variant("uniform_int4", m))
    g = size_report(m, resolve_variant("uniform_int4_g32", m))
    a = size_report(m, resolve_variant("uniform_int4_asym_g32", m))
    # fc2 of the encoder block is 13 x 52: 2 groups of 32 per row -> 13 extra scales of 4 bytes
    assert g.paper_bytes > q.paper_bytes and a.paper_bytes > g.paper_bytes
    layer = m.encoder.blocks[0].mlp.fc2
    from mbq.quant.size import quantized_weight_bytes

    assert quantized_weight_bytes(13, 52, 4, {"group_size": 32}, paper=True) == round(13 * 52 / 2) + 4 * 13 * 2
    assert quantized_weight_bytes(13, 52, 3, {"group_size": 32, "symmetric": False}, paper=True) == (
        round(13 * 52 * 3 / 8) + 4 * 26 + round(26 * 3 / 8)
    )
    assert layer.weight.shape == (13, 52)


def test_variants_list_is_complete_on_meta(dinowm):
    for n in list_variant_names():
        size_report(dinowm, resolve_variant(n, dinowm))
