"""The CLI as scripts use it: every listing piped through `cat` shows every number and header whole
(real processes, a real pipe, $COLUMNS set narrow on purpose), every listing has a --json form that
agrees with its table, and `mbq export episodes` / `mbq.export.load_episodes` give one record per
episode with its provenance."""

from __future__ import annotations

import csv
import io
import json
import os
import re
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from helpers.fault_common import BUDGET_TOML
from mbq.cli import app

runner = CliRunner()
MBQ = f"{sys.executable} -m mbq"


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    """A tiny checkpoint and a registry with two variants x one seed x two episodes at budget `tiny`."""
    from mbq.model import build_model, save_checkpoint

    d = tmp_path_factory.mktemp("scripting")
    save_checkpoint(build_model("tiny"), d / "tiny-model")
    (d / "budgets.toml").write_text(BUDGET_TOML)
    env = {"MBQ_BUDGETS": str(d / "budgets.toml"), "MBQ_MODEL": str(d / "tiny-model"), "MBQ_DB": str(d / "r.db")}
    r = runner.invoke(app, ["plan", "-b", "tiny", "-v", "fp32", "-v", "uniform_int4", "--seed", "1", "-n", "2"], env=env)
    assert r.exit_code == 0, r.output
    return d, env


def _piped(cmd: str, env: dict) -> str:
    """`mbq CMD | cat` in a real shell, with a narrow $COLUMNS that a pipe must ignore."""
    full = dict(os.environ, **env, COLUMNS="40", OMP_NUM_THREADS="1")
    r = subprocess.run(f"{MBQ} {cmd} | cat", shell=True, env=full, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "error" not in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert "…" not in r.stdout, f"{cmd}: a cut cell\n{r.stdout}"
    return r.stdout


def _json(argv: list[str], env: dict) -> dict:
    r = runner.invoke(app, [*argv, "--json"], env=env)
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout)


def test_runs_list_piped_shows_every_number_and_header(home):
    d, env = home
    out = _piped("runs list", env)
    for header in ("run", "variant", "budget", "goals", "seed", "state", "eps", "success", "final dist", "s/ep"):
        assert re.search(rf"\b{re.escape(header)}\b", out), header
    runs = _json(["runs", "list"], env)["runs"]
    assert len(runs) == 2
    for r in runs:
        row = next(ln for ln in out.splitlines() if re.search(rf"\b{r['id']}\b.*{r['variant']}\b", ln))
        for v in (r["success_rate"], r["mean_final_dist"], r["mean_wall_time_s_batch_share"]):
            assert f"{v:.2f}" in row, (v, row)
        assert r["goal_set"] in row and f"{r['episodes_done']}/{r['episodes_asked']}" in row


def test_runs_show_piped_shows_every_number(home):
    d, env = home
    out = _piped("runs show 1", env)
    doc = _json(["runs", "show", "1"], env)
    assert doc["variant_hash"] in out and doc["model_hash"][:16] in out
    assert "s (batch share)" in out
    for e in doc["episodes"]:
        row = next(ln for ln in out.splitlines() if ln.startswith("│") and ln.split("│")[1].strip() == str(e["episode"]))
        for v in (e["init_dist"], e["final_dist"], e["wall_time_s_batch_share"]):
            assert f"{v:.2f}" in row, (v, row)
        for name, v in e["signals"].items():
            assert f"{v:.3f}" in row, (name, v, row)
        assert f"{e['forward_passes']:,}" in row


def test_goals_and_variants_piped(home):
    d, env = home
    out = _piped("goals show", env)
    for g in _json(["goals", "show"], env)["goals"]:
        assert f"({g['start'][0]:.2f}, {g['start'][1]:.2f})" in out and f"{g['init_dist']:.2f}" in out
    out = _piped("variants list", env)
    for v in _json(["variants", "list"], env)["variants"]:
        assert re.search(rf"^\s*{re.escape(v['name'])}\s+{v['content_hash'][:8]}\b.*{v['size_mib']:.3f}", out, re.M), v["name"]
    out = _piped("variants show e6p4", env)
    doc = _json(["variants", "show", "e6p4"], env)
    assert doc["content_hash"] in out and f"{doc['total_mib']:.3f}" in out
    for g in doc["groups"].values():
        assert f"{g['payload_bytes']:,}" in out


def test_stats_and_frontier_piped(home):
    d, env = home
    out = _piped("stats paired fp32 uniform_int4 --resamples 200", env)
    doc = _json(["stats", "paired", "fp32", "uniform_int4", "--resamples", "200"], env)
    (res,) = doc["per_budget"]
    st = res["stats"]
    for key in ("success_a", "success_b"):
        assert f"{st[key]:.3f}" in out
    assert f"{st['delta']:+.3f}" in out and f"[{st['ci_low']:+.3f}, {st['ci_high']:+.3f}]" in out
    out = _piped("frontier", env)
    assert "CI seeds" in out and "Variant" in out and "[mbq]" in out
    for pt in _json(["frontier"], env)["points"]:
        row = next(ln for ln in out.splitlines() if re.search(rf"(^|\s){re.escape(pt['variant'])}\s", ln))
        assert f"{pt['success']:.2f}" in row and f"[{pt['ci_low']:.2f}, {pt['ci_high']:.2f}]" in row, row


def test_export_has_one_row_per_episode_with_provenance(home):
    from mbq.export import FIELDS, NOT_RECORDED, load_episodes

    d, env = home
    recs = load_episodes(d / "r.db")
    assert len(recs) == 4 and {r["variant"] for r in recs} == {"fp32", "uniform_int4"}
    for r in recs:
        assert list(r)[: len(FIELDS)] == list(FIELDS)
        assert len(r["model_hash"]) == 64 and len(r["variant_hash"]) == 64 and len(r["budget_hash"]) == 64
        assert r["budget"] == "tiny" and r["goal_set"] == "wall" and r["seed"] == 1
        assert r["code_version"].startswith("mbq ") and isinstance(r["noise_seed"], int)
        assert r["actions"] == NOT_RECORDED or len(json.loads(r["actions"])) == r["env_steps"]
    r = runner.invoke(app, ["export", "episodes"], env=env)
    assert r.exit_code == 0
    rows = list(csv.DictReader(io.StringIO(r.stdout)))
    assert [(x["variant"], int(x["episode"])) for x in rows] == [(x["variant"], x["episode"]) for x in recs]
    assert rows[0]["model_hash"] == recs[0]["model_hash"] and float(rows[0]["init_dist"]) == recs[0]["init_dist"]
    out = d / "e.jsonl"
    r = runner.invoke(app, ["export", "episodes", "-f", "jsonl", "-o", str(out), "-v", "fp32"], env=env)
    assert r.exit_code == 0, r.output
    lines = [json.loads(ln) for ln in out.read_text().splitlines()]
    assert len(lines) == 2 and all(x["variant"] == "fp32" for x in lines)
    assert lines[0]["budget_settings"]["goal_H"] == 2  # settings as an object, not a string


def test_episodes_frame_matches_the_records(home):
    pd = pytest.importorskip("pandas")
    from mbq.export import episodes_frame, load_episodes

    d, _ = home
    df = episodes_frame(d / "r.db", budget="tiny")
    assert isinstance(df, pd.DataFrame) and len(df) == len(load_episodes(d / "r.db"))


def test_the_loader_does_not_need_pandas():
    """mbq.export imports neither pandas nor the CLI's front end."""
    code = "import sys, mbq.export; assert 'pandas' not in sys.modules and 'typer' not in sys.modules and 'rich' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_episodes_frame_without_pandas_names_the_install(home):
    import importlib.util

    from mbq.errors import InputError
    from mbq.export import episodes_frame

    if importlib.util.find_spec("pandas") is not None:
        pytest.skip("pandas is installed")
    d, _ = home
    with pytest.raises(InputError, match="pip install pandas"):
        episodes_frame(d / "r.db")


def test_stored_actions_replay_to_the_stored_final_state(home):
    """Every planned episode keeps its executed actions: replayed from its start under the Wall rules
    they end exactly at the stored final state; `runs show --episode` lists them and `env render --run`
    draws them."""
    import numpy as np

    from mbq.env import rollout_batch
    from mbq.export import load_episodes

    d, env = home
    for r in load_episodes(d / "r.db"):
        acts = np.array(json.loads(r["actions"]), dtype=np.float64).reshape(1, -1, 2)
        lay = json.loads(r["layout"])
        end = rollout_batch(np.array([[r["start_x"], r["start_y"]]]), acts, lay["W"], lay["D"])[0, -1]
        assert acts.shape[1] == r["env_steps"]
        assert (end[0], end[1]) == (r["final_x"], r["final_y"])  # exact: the planner stepped the same function
    doc = _json(["runs", "show", "1", "--episode", "0"], env)
    assert len(doc["steps"]) == recs_steps(d, 1, 0) and doc["steps"][0]["step"] == 1
    out = d / "ep.png"
    r = runner.invoke(app, ["env", "render", "--run", "1", "--episode", "1", "--out", str(out)], env=env)
    assert r.exit_code == 0 and out.stat().st_size > 1000 and "as stored" in r.stdout, r.output
    r = runner.invoke(app, ["runs", "show", "1", "--episode", "7"], env=env)
    assert r.exit_code == 1 and "no stored episode 7; stored: 0..1" in r.stderr


def recs_steps(d, run_id: int, episode: int) -> int:
    from mbq.export import load_episodes

    (r,) = [r for r in load_episodes(d / "r.db") if r["run_id"] == run_id and r["episode"] == episode]
    return r["env_steps"]


def test_episodes_stored_before_actions_were_kept_still_list_show_render_and_export(tmp_path):
    """The checked-in schema-v1 registry (episodes without actions), upgraded: listed, shown, drawn and
    exported, each saying the steps were not recorded."""
    import shutil
    from pathlib import Path

    from mbq.db import open_registry
    from mbq.export import NOT_RECORDED, load_episodes

    db = tmp_path / "old.db"
    shutil.copy(Path(__file__).parent / "data" / "registry_v1.db", db)
    open_registry(db).close()  # the upgrade any write command would make
    env = {"MBQ_DB": str(db)}
    r = runner.invoke(app, ["runs", "list"], env=env)
    assert r.exit_code == 0 and "2/2" in r.stdout, r.output
    r = runner.invoke(app, ["runs", "show", "1", "--episode", "0"], env=env)
    assert r.exit_code == 0 and "steps: not recorded" in r.stdout, r.output
    r = runner.invoke(app, ["env", "render", "--run", "1", "--episode", "0", "--out", str(tmp_path / "o.png")], env=env)
    assert r.exit_code == 0 and "actions not recorded" in r.stdout and (tmp_path / "o.png").exists(), r.output
    recs = load_episodes(db)
    assert len(recs) == 2 and all(x["actions"] == NOT_RECORDED for x in recs)
    r = runner.invoke(app, ["export", "episodes", "-f", "jsonl"], env=env)
    assert r.exit_code == 0 and [json.loads(ln)["actions"] for ln in r.stdout.splitlines()] == [NOT_RECORDED] * 2
