"""`mbq models inspect` and its pure core: the encoder's block share and the RTN latent errors."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from mbq.cli import app
from mbq.model import Normalization, build_model, save_checkpoint
from mbq.model.inspect import BITS, _rtn_copy, block_share, inspect_model, task_trajectories


@pytest.fixture(scope="module")
def tiny():
    m = build_model("tiny", seed=3, norm=Normalization((0.0, 0.0), (0.8, 0.8), (32.0, 32.0), (16.0, 16.0)))
    m.eval()
    return m


def test_block_share_is_zero_without_blocks_and_matches_a_direct_computation(tiny):
    im, _, _ = task_trajectories(16, n=4, steps=1)
    x = tiny.preprocess(im.reshape(-1, 16, 16, 3))
    enc = tiny.encoder
    s = block_share(enc, x)
    # direct: embedding path vs what the blocks add, on the patch tokens
    with torch.no_grad():
        e = enc.patch_embed(x) + enc.pos_embed[:, 1:]
        h = enc.tokens(x)  # normed; recompute the pre-norm stream by hand
        tok = torch.cat([enc.cls_token.expand(len(x), -1, -1), enc.patch_embed(x)], 1) + enc.pos_embed
        for blk in enc.blocks:
            tok = blk(tok)
        r = tok[:, 1:] - e
    want = float(r.norm(dim=-1).sum() / (e.norm(dim=-1).sum() + r.norm(dim=-1).sum()))
    assert s.share == pytest.approx(want, rel=1e-5)
    assert 0 < s.share < 1 and s.frames == len(x)
    assert torch.allclose(enc.norm(tok), h)
    silent = build_model("tiny", seed=3)
    for blk in silent.encoder.blocks:
        blk.ls1.gamma.data.zero_()
        blk.ls2.gamma.data.zero_()
    z = block_share(silent.encoder, x)
    assert z.share == 0.0 and z.displacement == 0.0


def test_rtn_copy_quantizes_one_group_only(tiny):
    q = _rtn_copy(tiny, "encoder", 2)
    a, b = tiny.state_dict(), q.state_dict()
    changed = {k for k in a if not torch.equal(a[k], b[k])}
    assert changed and all(k.startswith("encoder.blocks.") and k.endswith(".weight") for k in changed)
    assert all(torch.equal(a[k], b[k]) for k in a if k.startswith("predictor."))
    # 2-bit symmetric RTN per output channel: at most 3 distinct levels per row
    w = q.encoder.blocks[0].mlp.fc1.weight
    assert max(len(torch.unique(row)) for row in w) <= 3


def test_inspect_model_errors_fall_with_bits_and_round_trip_to_json(tiny):
    im, pr, ac = task_trajectories(16, n=6, steps=3)
    r = inspect_model(tiny, im, pr, ac)
    assert r.bits == BITS and r.k == 3
    for series in (r.encoder_latent, r.predictor_1step, r.predictor_kstep):
        assert set(series) == set(BITS)
        assert series[8] < series[4] < series[2]
        assert all(v >= 0 for v in series.values())
    d = json.loads(json.dumps(r.to_dict()))
    assert d["block_share"]["share"] == r.block_share.share and d["predictor_kstep"]["2"] == r.predictor_kstep[2]


def test_models_inspect_cli_json_table_figure_and_bad_input(tiny, tmp_path):
    folder = save_checkpoint(tiny, tmp_path / "ck", seed=3, dataset_hash="x", metrics={})
    runner = CliRunner()
    res = runner.invoke(app, ["models", "inspect", str(folder), "--json", "--episodes", "4", "--steps", "2"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.output)
    assert d["k"] == 2 and set(d["encoder_latent"]) == {"8", "6", "4", "3", "2"} and 0 <= d["block_share"]["share"] <= 1
    fig = tmp_path / "fig" / "inspect.png"
    res = runner.invoke(app, ["models", "inspect", str(folder), "--episodes", "4", "--steps", "2", "--figure", str(fig)])
    assert res.exit_code == 0, res.output
    flat = " ".join(res.output.split())
    assert "blocks' share of its output" in flat and flat.count(" %") >= 4 * 5  # 4 columns x 5 widths
    assert fig.is_file() and fig.read_bytes()[:4] == b"\x89PNG"
    res = runner.invoke(app, ["models", "inspect", str(folder), "--figure", str(tmp_path / "x.gif")])
    assert res.exit_code == 1 and "error:" in res.output and ".png" in res.output
    res = runner.invoke(app, ["models", "inspect", str(tmp_path / "nope")])
    assert res.exit_code == 1 and "error:" in res.output


def test_the_shipped_default_encoders_blocks_make_at_least_half_of_its_output():
    res = CliRunner().invoke(app, ["models", "inspect", "default", "--json", "--episodes", "8", "--steps", "2"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.output)
    assert d["block_share"]["share"] >= 0.5
    # a 4-bit encoder moves the latents measurably (the old default's moved them 0.3 %)
    assert d["encoder_latent"]["4"] > d["encoder_latent"]["8"]
