"""`mbq study run --sequential`: looks planned in stages, stopping, the design files, and a real kill + resume."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import pytest
from typer.testing import CliRunner

from helpers.fault_common import MBQ, n_episodes, outcomes, query, run, start, wait_until
from helpers.study_tiny import TINY_STUDY, make_tiny_study
from mbq.cli import app
from mbq.records import EpisodeRecord
from mbq.stats import sequential as sq
from mbq.study.design import plan_comparisons
from mbq.study.runner import StudyCell
from mbq.study.sequential import sequential_state
from mbq.study.spec import parse_study

SEQ_STUDY = TINY_STUDY.split("[[stage]]")[0] + """[[stage]]
name = "f"
budgets = ["t1"]
seeds = [1, 2]
variants = ["fp32", "uniform_int4", "mixed_int4"]

[[comparison]]
a = "mixed_int4"
b = "uniform_int4"
budget = "t1"
looks = [2, 4, 6]

[[comparison]]
a = "fp32"
b = "uniform_int4"
budget = "t1"
delta = 0.3
discordance = 0.4
looks = [2, 4]
"""


def _plans(text: str, episodes: int = 2):
    spec = parse_study(text)
    cells = [StudyCell(h, h, "t1", s, episodes, ("f",), (h,)) for h in ("hf", "hu", "hm") for s in (1, 2)]
    return plan_comparisons(spec, cells, {"fp32": "hf", "uniform_int4": "hu", "mixed_int4": "hm"})


def _rec(h, seed, ep, ok):
    return EpisodeRecord(h, h, "t1", seed, ep, ok, 1.0)


def test_state_stops_a_comparison_at_the_look_that_decides_it():
    text = SEQ_STUDY.replace("looks = [2, 4, 6]", "looks = [10, 20, 30]")
    plans = _plans(text)
    # mixed wins every pair, uniform none: 10 of 10 discordant pairs to A at look 1, 20 of 20 at look 2
    recs = [_rec("hm", s, e, True) for s in (1, 2) for e in range(15)] + \
           [_rec("hu", s, e, False) for s in (1, 2) for e in range(15)]
    st = sequential_state(recs, plans)[0]
    d = sq.SequentialDesign((10, 20, 30))
    expected = sq.sequential_test(d, [10, 20], [0, 0])
    assert st.result.decision == expected.decision == sq.A_BETTER
    assert st.result.stop_look == expected.stop_look == 2 and st.result.pairs_saved == 10
    assert st.episodes_needed == 10  # the stopping look's episodes per seed: nothing more to plan
    # a missing episode leaves its look incomplete: look 1 (episodes 0-4 per seed) is taken, look 2 is next
    st2 = sequential_state([r for r in recs if not (r.seed == 2 and r.episode == 9 and r.variant == "hu")], plans)[0]
    assert len(st2.result.rows) == 1 and not st2.result.stopped and st2.episodes_needed == 10


def test_run_sequential_plans_looks_and_writes_the_design(tmp_path):
    path = make_tiny_study(tmp_path / "s", SEQ_STUDY)
    db = tmp_path / "r.db"
    r = CliRunner().invoke(app, ["study", "run", str(path), "--sequential", "-w", "1", "--db", str(db),
                                 "--out", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    assert "sequential comparisons" in r.output and "round 1" in r.output
    doc = json.loads((tmp_path / "out" / "sequential.json").read_text())
    assert doc["preregistered"] is True
    by = {c["comparison"]: c["result"] for c in doc["comparisons"]}
    for label, n_looks in (("mixed_int4 vs uniform_int4 @ t1", 3), ("fp32 vs uniform_int4 @ t1", 2)):
        res = by[label]
        assert res["stopped"] and 1 <= res["stop_look"] <= n_looks
        assert len(res["rows"]) == res["stop_look"]
    design = (tmp_path / "out" / "report" / "design.md").read_text()
    assert "exploratory" in design and "before any of its episodes were stored" in design
    # every look taken is in the registry, and no cell has more episodes than its comparisons needed
    looks = query(db, "SELECT comparison, look, pairs FROM sequential_looks ORDER BY comparison, look")
    assert looks == sorted((lab, row["look"], row["pairs"]) for lab, res in by.items() for row in res["rows"])
    need = max(by["mixed_int4 vs uniform_int4 @ t1"]["pairs_used"], by["fp32 vs uniform_int4 @ t1"]["pairs_used"])
    assert n_episodes(db) <= 3 * need
    assert query(db, "SELECT COUNT(*) FROM study_files") == [(1,)]
    # `study show` of a sequential study file: every comparison's state, nothing left to plan
    path.write_text(SEQ_STUDY.replace("episodes = 2\n", "episodes = 2\nsequential = true\n", 1))
    r = CliRunner().invoke(app, ["study", "show", str(path), "--db", str(db)], env={"COLUMNS": "250"})
    assert r.exit_code == 0, r.output
    assert "sequential comparisons" in r.output and "to plan" not in r.output
    assert f"{by['mixed_int4 vs uniform_int4 @ t1']['stop_look']}/3" in r.output


@pytest.mark.slow
def test_killed_sequential_study_resumes_to_the_same_decisions(tmp_path):
    folder = tmp_path / "s"
    path = make_tiny_study(folder, SEQ_STUDY.replace("looks = [2, 4, 6]", "looks = [2, 4, 6, 8]"))
    env = {**__import__("os").environ, "OMP_NUM_THREADS": "1", "COLUMNS": "200"}
    env.pop("MBQ_DB", None)

    def cmd(db, out):
        return [*MBQ, "study", "run", str(path), "--sequential", "-w", "1", "--db", str(db), "--out", str(out)]

    ref_db, db = tmp_path / "ref.db", tmp_path / "killed.db"
    r = run(cmd(ref_db, tmp_path / "ref"), env)
    assert r.returncode == 0, r.stdout + r.stderr
    total = n_episodes(ref_db)

    p = start(cmd(db, tmp_path / "killed"), env)
    try:
        # killed after its first look's episodes are stored, while the next round plans
        hit = wait_until(lambda: n_episodes(db) >= 7, p, timeout=240, poll=0.005)
        assert hit and p.poll() is None, f"the run ended before the kill point: {p.communicate()}"
        p.send_signal(signal.SIGKILL)
    finally:
        p.wait(timeout=60)
        p.communicate()
    assert p.returncode == -signal.SIGKILL
    assert 7 <= n_episodes(db) < total
    r = run(cmd(db, tmp_path / "killed"), env)
    assert r.returncode == 0, r.stdout + r.stderr

    def decisions(out: Path):
        doc = json.loads((out / "sequential.json").read_text())
        return {c["comparison"]: (c["result"]["decision"], c["result"]["stop_look"], c["result"]["pairs_used"],
                                  [(x["a_only"], x["b_only"]) for x in c["result"]["rows"]]) for c in doc["comparisons"]}

    assert decisions(tmp_path / "killed") == decisions(tmp_path / "ref")
    assert outcomes(db) == outcomes(ref_db)
    assert query(db, "SELECT comparison, look, pairs, a_only, b_only, decision FROM sequential_looks ORDER BY 1, 2") == \
        query(ref_db, "SELECT comparison, look, pairs, a_only, b_only, decision FROM sequential_looks ORDER BY 1, 2")


def test_sequential_key_and_fixed_runs_write_the_design(tmp_path):
    assert parse_study(SEQ_STUDY.replace('episodes = 2\n', 'episodes = 2\nsequential = true\n', 1)).sequential
    assert not parse_study(SEQ_STUDY).sequential
    path = make_tiny_study(tmp_path / "s", SEQ_STUDY)
    db = tmp_path / "r.db"
    r = CliRunner().invoke(app, ["study", "run", str(path), "-w", "1", "--db", str(db), "--out", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    design = (tmp_path / "out" / "report" / "design.md").read_text()
    assert "Fixed design" in design and "| mixed_int4 vs uniform_int4 @ t1 | 4 |" in design
    assert "underpowered: 4 pairs" in design and "before any of its episodes were stored" in design
    assert query(db, "SELECT name, episodes_before FROM study_files") == [("tinystudy", 0)]
    assert not (tmp_path / "out" / "sequential.json").exists()


def test_a_batch_oracle_budget_is_refused_before_planning(tmp_path):
    text = SEQ_STUDY.replace("[budgets.t1]\n", '[budgets.t1]\noracle_stop = "batch"\n', 1)
    path = make_tiny_study(tmp_path / "s", text)
    db = tmp_path / "r.db"
    r = CliRunner().invoke(app, ["study", "run", str(path), "--sequential", "-w", "1", "--db", str(db),
                                 "--out", str(tmp_path / "out")])
    assert r.exit_code == 1 and "one oracle batch" in r.output and "bA_nooracle" in r.output
    assert n_episodes(db) == 0
