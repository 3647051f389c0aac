"""`mbq quantize` and `mbq variants` through the real CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mbq.cli import app

runner = CliRunner()


@pytest.fixture()
def tiny_ckpt(tmp_path) -> Path:
    mm = pytest.importorskip("mbq.model")
    return mm.save_checkpoint(mm.build_model("tiny", seed=1), tmp_path / "tiny")


def test_variants_list_on_dinowm_shape():
    r = runner.invoke(app, ["variants", "list", "--model", "dinowm"])
    assert r.exit_code == 0, r.output
    line = next(ln for ln in r.stdout.splitlines() if ln.strip().startswith("encfp16_0 "))
    assert "68.124" in line and "uniform_int4" in line
    assert "138.841" in next(ln for ln in r.stdout.splitlines() if ln.strip().startswith("mixed_int4 "))


def test_variants_show_fp16_notes_the_original():
    r = runner.invoke(app, ["variants", "show", "fp16", "--model", "dinowm"])
    assert r.exit_code == 0, r.output
    assert "original" in r.stdout and "fp32" in r.stdout and "102.493" in r.stdout


def test_unknown_variant_is_one_line_error():
    r = runner.invoke(app, ["variants", "show", "uniform_int9"])
    assert r.exit_code == 1
    assert r.stderr.startswith("error: unknown variant 'uniform_int9'") and "uniform_int4" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.output


def test_quantize_writes_artifact_and_prints_sizes(tiny_ckpt, tmp_path):
    r = runner.invoke(app, ["quantize", "uniform_int3", "--model", str(tiny_ckpt)])
    assert r.exit_code == 0, r.output
    folders = list((tmp_path / "mbq-artifacts" / "variants").iterdir())
    assert len(folders) == 1 and folders[0].name.endswith("-uniform_int3")
    doc = json.loads((folders[0] / "variant.json").read_text())
    assert folders[0].name.startswith(doc["variant"]["content_hash"][:12])
    assert "encoder" in r.stdout and "predictor" in r.stdout and "total" in r.stdout
    assert f"{(folders[0] / 'weights.safetensors').stat().st_size:,}" in r.stdout


def test_quantize_list_layers_and_custom_map(tiny_ckpt, tmp_path):
    bm = tmp_path / "map.toml"
    bm.write_text('default = 32\n[bits]\n"predictor.*" = 5\n')
    r = runner.invoke(app, ["quantize", str(bm), "--model", str(tiny_ckpt), "--list-layers"], terminal_width=200)
    assert r.exit_code == 0, r.output
    pred = [ln for ln in r.stdout.splitlines() if "predictor." in ln]
    enc = [ln for ln in r.stdout.splitlines() if "encoder.blocks." in ln]
    assert pred and all("int5" in ln for ln in pred) and enc and all("fp32" in ln for ln in enc)
    assert not (tmp_path / "mbq-artifacts").exists()
    out = tmp_path / "custom-out"
    r = runner.invoke(app, ["quantize", str(bm), "--model", str(tiny_ckpt), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert (out / "weights.safetensors").exists()


def test_bad_bitmap_is_one_line_error(tiny_ckpt, tmp_path):
    bm = tmp_path / "bad.toml"
    bm.write_text('[bits]\n"decoder.*" = 4\n')
    r = runner.invoke(app, ["quantize", str(bm), "--model", str(tiny_ckpt)])
    assert r.exit_code == 1 and "matches no quantizable layer" in r.stderr


def test_core_does_not_import_the_front_end():
    code = "import sys, mbq.quant; bad = [m for m in ('typer', 'rich', 'sqlmodel', 'matplotlib', 'mbq.db') if m in sys.modules]; print(bad)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_quantize_finds_a_registry_model_by_name_and_writes_beside_the_registry(tiny_ckpt, tmp_path):
    from mbq.db import open_registry

    db = tmp_path / "study" / "sweep.db"
    db.parent.mkdir()
    with open_registry(db) as reg:
        reg.upsert_model("mywm", "h" * 64, path=str(tiny_ckpt))
    r = runner.invoke(app, ["quantize", "uniform_int3", "--model", "mywm", "--db", str(db)])
    assert r.exit_code == 0, r.output
    (folder,) = (tmp_path / "study" / "sweep-artifacts" / "variants").iterdir()
    assert folder.name.endswith("-uniform_int3") and (folder / "weights.safetensors").exists()
    assert not (tmp_path / "mbq-artifacts").exists()
    r = runner.invoke(app, ["variants", "show", "mixed_int4", "--model", "mywm", "--db", str(db)])
    assert r.exit_code == 0 and "sizes on mywm" in r.stdout

    r = runner.invoke(app, ["quantize", "uniform_int3", "--model", "nosuch", "--db", str(db)])
    assert r.exit_code == 1 and len(r.stderr.strip().splitlines()) == 1
    assert r.stderr.startswith("error: unknown model 'nosuch'; valid: default, pusht, mywm"), r.stderr
