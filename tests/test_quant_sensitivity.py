"""mbq sensitivity and mbq allocate: measurement on a tiny model, the MILP against brute force, exact sizes."""

from __future__ import annotations

import itertools
import json

import pytest
import torch
from typer.testing import CliRunner

from mbq.errors import ConfigError
from mbq.quant import resolve_variant, size_report
from mbq.quant.allocate import allocate, allocation_variant, fixed_bytes, frontier_sizes, layer_bytes
from mbq.quant.groups import quantizable_linears
from mbq.quant.sensitivity import (SensitivityResult, SensitivityRow, SensitivitySettings, block_of,
                                   measure_sensitivity, result_from_dict)

SMALL = SensitivitySettings(bits=(2, 8), problems=1, samples=6, horizon=2, topk=2, calib_episodes=1)


@pytest.fixture(scope="module")
def tiny():
    from mbq.model import build_model

    return build_model("tiny", seed=0).eval()


def test_block_of():
    assert block_of("encoder.blocks.3.attn.qkv") == "encoder.blocks.3"
    assert block_of("predictor.transformer.layers.2.1.net.1") == "predictor.transformer.layers.2"
    assert block_of("encoder.head") == "encoder.head"


def test_measure_sensitivity_tiny(tiny):
    before = {k: v.clone() for k, v in tiny.state_dict().items()}
    res = measure_sensitivity(tiny, SMALL)
    after = tiny.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # restored
    layers = list(quantizable_linears(tiny))
    blocks = {block_of(n) for n in layers}
    assert len(res.rows) == (len(layers) + len(blocks)) * 2
    by = {(r.unit, r.bits): r for r in res.rows}
    for u in layers + sorted(blocks):
        lo, hi = by[(u, 2)], by[(u, 8)]
        assert hi.weight_err < lo.weight_err and hi.output_err < lo.output_err
        assert -1 <= lo.rank_rho <= 1 and lo.planning == pytest.approx(1 - lo.rank_rho)
        assert 0 <= lo.elite_overlap <= 1
    # a block's output error pools its layers: between their smallest and largest
    b = sorted(blocks)[0]
    members = [by[(n, 2)].output_err for n in layers if block_of(n) == b]
    assert min(members) - 1e-12 <= by[(b, 2)].output_err <= max(members) + 1e-12
    back = result_from_dict(json.loads(json.dumps(res.to_dict())))
    assert back.rows == res.rows and back.settings == res.settings
    units, widths, vals = res.table("weight_err")
    assert widths == [2, 8] and vals.shape == (len(blocks), 2)


def _synthetic(model, widths, seed=0, kind="block"):
    g = torch.Generator().manual_seed(seed)
    rows = []
    units = {}
    for n in quantizable_linears(model):
        units.setdefault(block_of(n) if kind == "block" else n, []).append(n)
    for u in units:
        scale = float(torch.rand(1, generator=g)) + 0.1
        for w in widths:
            if w == 32:
                continue
            v = scale * 2.0 ** (-w) * (1 + 0.3 * float(torch.rand(1, generator=g)))
            rows.append(SensitivityRow(unit=u, kind=kind, group=u.split(".")[0], bits=w, n_weights=1, weight_err=v,
                                       output_err=v, latent_err=v, rank_rho=1 - v, rank_tau=1 - v,
                                       elite_overlap=1.0, action_shift=0.0, planning=v))
    return SensitivityResult(SensitivitySettings(bits=tuple(w for w in widths if w != 32)), tuple(rows)), units


@pytest.mark.parametrize("target", ["uniform_int4", "e6p4", "mixed_int4"])
def test_allocate_matches_brute_force_and_exact_size(tiny, target):
    widths = (2, 4, 8, 32)
    sens, units = _synthetic(tiny, widths)
    budget = size_report(tiny, resolve_variant(target, tiny)).paper_bytes
    alloc = allocate(tiny, sens, size_bytes=budget, widths=widths)
    lins = quantizable_linears(tiny)
    fixed = fixed_bytes(tiny)
    cost = {(r.unit, r.bits): r.planning for r in sens.rows}
    best = None
    for combo in itertools.product(widths, repeat=len(units)):  # naive reference: every allocation
        size = fixed + sum(layer_bytes(lins[n], w, {}) for u, w in zip(units, combo) for n in units[u])
        if size > budget:
            continue
        c = sum(0.0 if w == 32 else cost[(u, w)] for u, w in zip(units, combo))
        if best is None or c < best[0] - 1e-15:
            best = (c, size)
    assert alloc.objective == pytest.approx(best[0], rel=1e-9, abs=1e-15)
    assert alloc.paper_bytes <= budget
    rv, text = allocation_variant(tiny, alloc, "a1")
    assert size_report(tiny, rv).paper_bytes == alloc.paper_bytes  # to the byte
    assert rv.bitmap == dict(sorted(alloc.layer_bits.items()))


def test_allocate_layers_avg_bits_frontier_and_errors(tiny):
    sens, _ = _synthetic(tiny, (2, 3, 4, 16), kind="layer")
    a = allocate(tiny, sens, avg_bits=3.0, widths=(2, 3, 4, 16), kind="layer")
    assert a.mean_bits <= 3.0 + 1e-12
    sizes = frontier_sizes(tiny, (2, 3, 4, 16), 3)
    assert sizes == sorted(sizes) and len(sizes) == 3
    allocs = [allocate(tiny, sens, size_bytes=s, widths=(2, 3, 4, 16), kind="layer") for s in sizes]
    objs = [x.objective for x in allocs]
    assert objs[0] >= objs[1] >= objs[2]  # more bytes never cost sensitivity
    with pytest.raises(ConfigError, match="no allocation fits"):
        allocate(tiny, sens, size_bytes=sizes[0] - 1, widths=(2, 3, 4, 16), kind="layer")
    with pytest.raises(ConfigError, match="no sensitivity measured"):
        allocate(tiny, sens, size_bytes=sizes[-1], widths=(2, 6), kind="layer")
    with pytest.raises(ConfigError):
        allocate(tiny, sens, widths=(2, 3))


def test_allocation_name_resolves_to_a_bitmap_under_the_target_size(tiny, tmp_path):
    from mbq.allocation import resolve_allocation_name

    st = SensitivitySettings(bits=(2, 4, 8, 16), problems=1, samples=6, horizon=2, topk=2, calib_episodes=1)
    path = resolve_allocation_name("alloc_output_at_uniform_int4", tiny, None, tmp_path, settings=st)
    rv = resolve_variant(path, tiny)
    assert rv.name == "alloc_output_at_uniform_int4"
    assert size_report(tiny, rv).paper_bytes <= size_report(tiny, resolve_variant("uniform_int4", tiny)).paper_bytes
    with pytest.raises(ConfigError):
        resolve_allocation_name("alloc_speed_at_uniform_int4", tiny, None, tmp_path, settings=st)


def test_cli_sensitivity_then_allocate(tmp_path):
    from mbq.cli import app
    from mbq.model import build_model, save_checkpoint

    save_checkpoint(build_model("tiny", seed=0), tmp_path / "tiny")
    db = tmp_path / "r.db"
    common = ["--model", str(tmp_path / "tiny"), "--db", str(db), "--problems", "1", "--samples", "6",
              "--calib-episodes", "1"]
    r = CliRunner().invoke(app, ["sensitivity", "--bits", "2", "--json", "--out", str(tmp_path / "fig"), *common])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)  # the progress bar goes to stderr
    assert doc["cached"] is False and len(doc["rows"]) > 0
    assert (tmp_path / "fig" / "sensitivity-planning.png").stat().st_size > 0
    import sqlite3

    with sqlite3.connect(db) as c:
        assert c.execute("SELECT COUNT(*) FROM sensitivities").fetchone()[0] == 1
    r = CliRunner().invoke(app, ["allocate", "--avg-bits", "5", "--widths", "2,32", "--json", *common])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)["allocations"][0]
    assert out["mean_bits"] <= 5
    from mbq.model import load_model

    m = load_model(tmp_path / "tiny")
    assert size_report(m, resolve_variant(out["file"], m)).paper_bytes == out["paper_bytes"]
    with sqlite3.connect(db) as c:  # the registry held the measurement: still one
        assert c.execute("SELECT COUNT(*) FROM sensitivities").fetchone()[0] == 1
        assert c.execute("SELECT COUNT(*) FROM variants WHERE name = ?", (out["name"],)).fetchone()[0] == 1
    r = CliRunner().invoke(app, ["allocate", "--size", "0.00001", "--widths", "2,32", *common])
    assert r.exit_code == 1 and "no allocation fits" in r.output
