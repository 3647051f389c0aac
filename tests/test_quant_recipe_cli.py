"""`mbq quantize --calib-episodes N --calib-seed S`: another calibration recipe of a GPTQ/AWQ variant is
another variant (hash, artifact, registry entry, bit-map file that plans it); RTN and HQQ refuse the flags."""

from __future__ import annotations

import json
import sqlite3

import pytest
from typer.testing import CliRunner

from fault_common import BUDGET_TOML, file_digest
from mbq.cli import app

runner = CliRunner()


@pytest.fixture
def tiny_ckpt(tmp_path):
    from mbq.model import build_model, save_checkpoint

    save_checkpoint(build_model("tiny", seed=0), tmp_path / "tiny")
    return tmp_path / "tiny"


def _variants(db):
    c = sqlite3.connect(db)
    try:
        return {n: (h, opts, path) for n, h, opts, path in c.execute(
            "SELECT v.name, v.content_hash, v.options_json, s.artifact_path FROM variants v "
            "JOIN variant_sizes s ON s.variant_id = v.id")}
    finally:
        c.close()


def test_a_recipe_is_its_own_variant(tiny_ckpt, tmp_path):
    from mbq.model import load_model
    from mbq.quant import resolve_variant

    db = tmp_path / "r.db"
    base = ["--model", str(tiny_ckpt), "--db", str(db)]
    for extra in (["--calib-episodes", "1"], ["--calib-episodes", "1", "--calib-seed", "1"], ["--calib-episodes", "1"]):
        r = runner.invoke(app, ["quantize", "uniform_int4_gptq", *extra, *base])
        assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["quantize", "e6p4_awq", "--calib-episodes", "1", "--calib-seed", "3", *base])
    assert r.exit_code == 0, r.output
    assert "calibration recipe: 1 episodes, seed 3" in r.output
    got = _variants(db)
    # the same recipe twice is one entry; every recipe its own hash
    assert set(got) == {"uniform_int4_gptq-calib1-seed0", "uniform_int4_gptq-calib1-seed1", "e6p4_awq-calib1-seed3"}
    assert len({h for h, _, _ in got.values()}) == 3
    assert json.loads(got["uniform_int4_gptq-calib1-seed1"][1])["calib_seed"] == 1
    m = load_model(tiny_ckpt)
    default = resolve_variant("uniform_int4_gptq", m)
    assert default.content_hash not in {h for h, _, _ in got.values()}
    for name, (h, _, folder) in got.items():
        # the artifact's bit-map file resolves to exactly this variant, and its artifact records it
        rv = resolve_variant(f"{folder}/bitmap.toml", m)
        assert (rv.name, rv.content_hash) == (name, h)
        with open(f"{folder}/variant.json") as f:
            assert json.load(f)["variant"]["content_hash"] == h

    # the bit-map file plans like any variant, under the recorded identity
    (tmp_path / "b.toml").write_text(BUDGET_TOML)
    folder = got["uniform_int4_gptq-calib1-seed1"][2]
    r = runner.invoke(app, ["plan", "-b", "tiny", "-v", f"{folder}/bitmap.toml", "--seed", "1", "-n", "1",
                            "--budgets", str(tmp_path / "b.toml"), *base])
    assert r.exit_code == 0, r.output
    c = sqlite3.connect(db)
    try:
        (planned,) = c.execute("SELECT v.content_hash FROM runs r JOIN variants v ON v.id = r.variant_id").fetchall()
    finally:
        c.close()
    assert planned[0] == got["uniform_int4_gptq-calib1-seed1"][0]


@pytest.mark.parametrize("argv", [
    ["quantize", "uniform_int4", "--calib-episodes", "2"],
    ["quantize", "uniform_int4_hqq", "--calib-seed", "1"],
    ["quantize", "w8a8", "--calib-episodes", "2"],
    ["quantize", "uniform_int4_gptq", "--calib-seed", "1", "--list-layers"],
])
def test_methods_without_calibration_refuse_the_flags(tiny_ckpt, tmp_path, argv):
    db = tmp_path / "r.db"
    r = runner.invoke(app, ["quantize", "fp32", "--model", str(tiny_ckpt), "--db", str(db)])
    assert r.exit_code == 0, r.output
    before = file_digest(db)
    r = runner.invoke(app, [*argv, "--model", str(tiny_ckpt), "--db", str(db)])
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.exit_code == 1 and len(err) == 1 and err[0].startswith("error: "), r.output
    assert "calib" in err[0] and file_digest(db) == before
    assert set(_variants(db)) == {"fp32"}
