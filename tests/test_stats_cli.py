"""`mbq stats` and `mbq import outcomes` through the CLI (CliRunner), on the original study's files."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mbq.cli import app

# copies of ../shared/testdata (the original study's files), so the tests run from a clean clone
TESTDATA = Path(__file__).resolve().parent / "data" / "original"
EPISODES = TESTDATA / "dino-mbquant_episode_outcomes_transition_run_v2.csv"
SUMMARY = TESTDATA / "dino-mbquant_summary_transition_run_v2.csv"
MECH = TESTDATA / "dino-mbquant_mechanistic_metrics.csv"
SOURCE = "import:" + EPISODES.name

runner = CliRunner()


def run(*args: str):
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def imported_db(tmp_path_factory) -> Path:
    db = tmp_path_factory.mktemp("reg") / "mbq.db"
    r = runner.invoke(app, ["import", "outcomes", str(EPISODES), "--summary", str(SUMMARY), "--mech", str(MECH), "--db", str(db)])
    assert r.exit_code == 0, r.output
    assert "350 episodes" in r.output and "35 runs" in r.output
    assert "encfp16_0, uniform_int4 are one configuration" in r.output.replace("\n", " ")
    return db


@pytest.fixture
def db(imported_db, tmp_path) -> Path:
    """A private copy, so a test that writes cannot disturb another."""
    p = tmp_path / "copy.db"
    shutil.copy(imported_db, p)
    return p


def test_reimport_is_idempotent(db):
    r = run("import", "outcomes", EPISODES, "--summary", SUMMARY, "--mech", MECH, "--db", db)
    assert r.exit_code == 0 and "already imported" in r.output


def test_import_reports_bad_rows_and_strict_refuses(tmp_path):
    bad = tmp_path / "bad.csv"
    lines = EPISODES.read_text().splitlines()
    lines[3] = lines[3].replace(",bA,1,", ",bA,one,", 1)
    bad.write_text("\n".join(lines[:12]) + "\n")
    r = run("import", "outcomes", bad, "--db", tmp_path / "a.db")
    assert r.exit_code == 0
    assert "line 4" in r.output and "seed='one'" in r.output
    r = run("import", "outcomes", bad, "--strict", "--db", tmp_path / "b.db")
    assert r.exit_code == 1 and "nothing imported" in r.output


def test_import_missing_columns_is_one_clear_error(tmp_path):
    f = tmp_path / "cut.csv"
    f.write_text("variant,budget_id,seed,episode_id\nfp16,bA,1,0\n")
    r = run("import", "outcomes", f, "--db", tmp_path / "c.db")
    assert r.exit_code == 1
    assert r.output.strip().startswith("error:") and "success, goal_distance_init" in r.output
    assert "Traceback" not in r.output


def test_import_dry_run_json(tmp_path):
    r = run("import", "outcomes", SUMMARY, "--dry-run", "--json", "--db", tmp_path / "d.db")
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert out["files"][0]["kind"] == "summary" and out["files"][0]["runs"] == 35 and out["stored"] is None
    assert not (tmp_path / "d.db").exists()


def test_paired_json_is_reproducible_and_matches_the_core(db):
    args = ("stats", "paired", "mixed_int4", "uniform_int4", "--json", "--seed", "5", "--resamples", "1000", "--db", db)
    r1, r2 = run(*args), run(*args)
    assert r1.exit_code == 0, r1.output
    d1 = json.loads(r1.output)
    assert d1 == json.loads(r2.output)
    assert d1["source"] == SOURCE and d1["bootstrap"]["seed"] == 5
    by = {x["budget"]: x["stats"] for x in d1["per_budget"]}
    # bA: 30 paired units (3 seeds x 10); the hand count from the CSV is 8 mixed-only and 2 uniform-only wins
    assert by["bA"]["n_units"] == 30 and (by["bA"]["a_only"], by["bA"]["b_only"]) == (8, 2)
    assert d1["pooled"]["stats"]["n_units"] == 50
    # the same through the pure API
    import mbq.stats as S
    from mbq.db import open_registry

    reg = open_registry(db, readonly=True)
    eps = reg.episode_records()
    idx = S.VariantIndex.build(reg.variant_infos(), eps)
    res = S.paired_result(eps, idx.resolve("mixed_int4"), idx.resolve("uniform_int4"), "bA", seed=5, n_resamples=1000)
    assert res.stats.to_dict() == by["bA"]


def test_paired_table_budget_filter_and_errors(db):
    r = run("stats", "paired", "fp32", "encfp16_0", "--budget", "bB", "--db", db)
    assert r.exit_code == 0, r.output
    assert "bB" in r.output and "pooled" not in r.output
    r = run("stats", "paired", "fp32", "nope", "--db", db)
    assert r.exit_code == 1 and "unknown variant 'nope'" in r.output and "uniform_int4" in r.output
    r = run("stats", "paired", "uniform_int4", "ret0_tail", "--db", db)
    assert r.exit_code == 1 and "one configuration" in r.output
    r = run("stats", "paired", "fp32", "uniform_int4", "--budget", "bZ", "--db", db)
    assert r.exit_code == 1 and "unknown budget 'bZ'" in r.output


def test_matchups_bins_mech_all_power(db):
    r = run("stats", "matchups", "fp32", "uniform_int4", "--json", "--db", db)
    rows = {x["budget"]: x for x in json.loads(r.output)["rows"]}
    assert (rows["bA"]["a_only"], rows["bA"]["b_only"]) == (15, 1)
    assert rows["pooled"]["n_units"] == rows["bA"]["n_units"] + rows["bB"]["n_units"]

    r = run("stats", "bins", "fp32", "mixed_int4", "uniform_int4", "--bins", "halves", "--budget", "bA", "--json", "--db", db)
    (b,) = json.loads(r.output)["bins"]
    assert b["n_bins"] == 2 and b["n_units"] == 30 and sum(b["units_per_bin"]) == 30

    r = run("stats", "mech", "--json", "--resamples", "300", "--db", db)
    m = json.loads(r.output)
    assert m["n_points"] == 35 and [x["signal"] for x in m["rows"]] == ["final_dist", "div_visual_emb", "div_proprio_emb"]
    assert all(x["rho"] < 0 for x in m["rows"])

    r = run("stats", "all", "--json", "--resamples", "300", "--db", db)
    rows = json.loads(r.output)["rows"]
    pairs = [(x["result"]["variant_a"], x["result"]["variant_b"], x["result"]["budget"]) for x in rows]
    assert pairs == [
        ("mixed_int8", "uniform_int8", "bA"), ("mixed_int4", "uniform_int4", "bA"),
        ("mixed_int3", "uniform_int3", "bA"), ("mixed_int4", "uniform_int4", "bB"),
    ]
    assert all(x["p_holm"] >= x["result"]["stats"]["p_sign"] for x in rows)
    r = run("stats", "all", "--db", db)
    assert r.exit_code == 0 and "Holm" in r.output

    r = run("stats", "power", "--delta", "0.2", "--discordance", "0.4", "--json")
    from mbq.stats import required_units

    assert json.loads(r.output)["n_units"] == required_units(0.2, 0.4).n_units
    r = run("stats", "power", "--delta", "0.6", "--discordance", "0.4")
    assert r.exit_code == 1 and "cannot exceed" in r.output


def test_several_sources_need_a_choice(db):
    r = run("import", "outcomes", SUMMARY, "--name", "second", "--db", db)
    assert r.exit_code == 0, r.output
    r = run("stats", "mech", "--db", db)
    assert r.exit_code == 1 and "--source" in r.output
    r = run("stats", "mech", "--source", "second", "--json", "--resamples", "100", "--db", db)
    assert r.exit_code == 0 and json.loads(r.output)["source"] == "import:second"
    r = run("stats", "mech", "--source", "elsewhere", "--db", db)
    assert r.exit_code == 1 and "unknown source" in r.output


def test_no_registry_is_a_clear_error(tmp_path):
    r = run("stats", "all", "--db", tmp_path / "none.db")
    assert r.exit_code == 1 and r.output.startswith("error:")


def test_import_app_is_exposed_for_other_importers():
    from mbq.commands.imports import import_app

    assert any(c.name == "outcomes" for c in import_app.registered_commands)


def _own_registry(path: Path, models: tuple[str, ...]) -> None:
    """A registry with this registry's own runs (written through the registry API, no planning)."""
    from mbq.db import open_registry

    reg = open_registry(path)
    gl = [dict(seed=1, episode=e, start_x=10.0, start_y=10.0, goal_x=50.0, goal_y=10.0 + e, init_dist=40.0 + e) for e in range(4)]
    reg.add_goals("wall", "wall", {"wall_x": 32, "door_y": 30}, "test", gl)
    goals = {g.episode: g.id for g in reg.goals("wall")}
    budget = reg.upsert_budget("bA", {"goal_H": 9})
    va = reg.upsert_variant("a" * 64, "mixed_int4", family="mixed", predictor_bits=4)
    vb = reg.upsert_variant("b" * 64, "uniform_int4", family="uniform", encoder_bits=4, predictor_bits=4)
    outcomes = {va: [1, 1, 1, 0], vb: [0, 0, 1, 0]}
    for mi, m in enumerate(models):
        mid = reg.upsert_model(m, f"{mi}" * 64)
        for vid, ys in outcomes.items():
            run = reg.get_or_create_run(mid, vid, budget, reg.goal_set("wall").id, 1, 4)
            for e, y in enumerate(ys):
                reg.record_episode(run, goals[e], e, success=bool(y), init_dist=40.0 + e, final_dist=1.0)
    reg.close()


def test_own_runs_and_model_choice(tmp_path):
    one = tmp_path / "one.db"
    _own_registry(one, ("m1",))
    r = run("stats", "paired", "mixed_int4", "uniform_int4", "--json", "--db", one)
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["source"] == "mbq"
    st = d["per_budget"][0]["stats"]
    assert (st["n_units"], st["a_only"], st["b_only"], st["both"], st["neither"]) == (4, 2, 0, 1, 1)
    two = tmp_path / "two.db"
    _own_registry(two, ("m1", "m2"))
    r = run("stats", "paired", "mixed_int4", "uniform_int4", "--db", two)
    assert r.exit_code == 1 and "several models" in r.output and "--model" in r.output
    r = run("stats", "paired", "mixed_int4", "uniform_int4", "--model", "m2", "--json", "--db", two)
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["per_budget"][0]["stats"]["n_units"] == 4  # not 8: the other model's units stay out
