"""The noise split: runs keyed by a planner-noise rep (migration run_noise_rep), `mbq plan --noise-reps`,
and the variance of success split into goal sampling and planner noise (`mbq stats variance`)."""

from __future__ import annotations

import hashlib
import json
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mbq.cli import app
from mbq.db import open_registry
from mbq.errors import InputError
from mbq.plan import episode_noise_seed
from mbq.records import EpisodeRecord
from mbq.stats import variance_components, variance_split

V1 = Path(__file__).parent / "data" / "registry_v1.db"
runner = CliRunner()


def test_old_registry_keeps_its_runs_as_rep_0_and_takes_new_reps(tmp_path):
    path = tmp_path / "v1.db"
    shutil.copy(V1, path)
    with sqlite3.connect(path) as c:
        before = c.execute("SELECT id, model_id, variant_id, budget_id, goal_set_id, seed, state FROM runs").fetchall()
        n_eps = c.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
    reg = open_registry(path)
    with sqlite3.connect(path) as c:
        after = c.execute("SELECT id, model_id, variant_id, budget_id, goal_set_id, seed, state, noise_rep FROM runs").fetchall()
        assert c.execute("SELECT COUNT(*) FROM episodes").fetchone()[0] == n_eps
        assert c.execute("PRAGMA foreign_key_check").fetchall() == []
        names = [r[0] for r in c.execute("SELECT name FROM schema_version ORDER BY version")]
    assert "run_noise_rep" in names
    assert [r[:-1] for r in after] == before and {r[-1] for r in after} == {0}
    assert len(reg.episode_records()) == n_eps  # rep 0 is what every statistic reads
    (rid, mid, vid, bid, gid, seed, _state) = before[0]
    # the same cell again is the same run; another rep is a new run of the same goals
    assert reg.get_or_create_run(mid, vid, bid, gid, seed, 2) == rid
    rep1 = reg.get_or_create_run(mid, vid, bid, gid, seed, 2, noise_rep=1)
    assert rep1 != rid and reg.run(rep1).noise_rep == 1
    with reg.engine.connect() as c:  # foreign keys are on again after the rebuild
        assert c.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    reg.close()


def test_noise_seed_of_rep_0_is_unchanged_and_reps_differ():
    old = int.from_bytes(hashlib.sha256(b"mbq-plan-noise/v1|wall|1|3").digest()[:8], "big") & (2**63 - 1)
    assert episode_noise_seed("wall", 1, 3) == old == episode_noise_seed("wall", 1, 3, 0)
    seeds = {episode_noise_seed("wall", 1, 3, r) for r in range(5)}
    assert len(seeds) == 5
    with pytest.raises(InputError):
        episode_noise_seed("wall", 1, 3, -1)


def test_variance_components_hand_worked():
    # goal 1 always succeeds, goal 2 never, goal 3 half the time: noise only in goal 3
    y = np.array([[1, 1], [0, 0], [1, 0]], dtype=float)
    vg, vn = variance_components(y)
    assert vn == pytest.approx(0.5 / 3)  # within: (0.25 + 0.25) / (3 * 1)
    msb = 2 * ((1 - 0.5) ** 2 + (0 - 0.5) ** 2 + 0) / 2
    assert vg == pytest.approx((msb - 0.5 / 3) / 2)
    with pytest.raises(InputError):
        variance_components(np.ones((1, 3)))


def _eps(p_goal, reps, rng):
    out = []
    for g, p in enumerate(p_goal):
        for k in range(reps):
            out.append(EpisodeRecord("v", "hv", "bA", 1 + g // 100, g % 100, bool(rng.random() < p), 10.0, noise_rep=k))
    return out


def test_variance_split_recovers_known_components():
    rng = np.random.default_rng(0)
    p = rng.beta(0.6, 0.6, 600)  # goals that mostly succeed or mostly fail: goal sampling dominates
    res = variance_split(_eps(p, 4, rng), "hv", "bA", n_resamples=300)
    assert (res.n_goals, res.n_reps) == (600, 4)
    assert res.var_noise == pytest.approx(np.mean(p * (1 - p)), abs=0.015)
    assert res.var_goal == pytest.approx(np.var(p), abs=0.02)
    assert res.share_noise_low < res.share_noise < res.share_noise_high
    assert res.noise_sd_at_n == pytest.approx(np.sqrt(res.var_noise / 50))
    # every goal at 0.5: all variance is planner noise
    flat = variance_split(_eps(np.full(400, 0.5), 3, rng), "hv", "bA", n_resamples=200)
    assert flat.share_noise > 0.9
    # without reps there is nothing to split
    with pytest.raises(InputError, match="--noise-reps"):
        variance_split(_eps(p[:10], 1, rng), "hv", "bA")


BUDGET_TOML = """
[budgets.tiny]
goal_H = 2
opt_steps = 1
max_iter = 1
samples = 16
topk = 4
"""


def test_plan_noise_reps_and_stats_variance(tmp_path, monkeypatch):
    from mbq.model import build_model, save_checkpoint

    ckpt = save_checkpoint(build_model("tiny"), tmp_path / "tiny-model")
    (tmp_path / "budgets.toml").write_text(BUDGET_TOML)
    monkeypatch.setenv("MBQ_BUDGETS", str(tmp_path / "budgets.toml"))
    monkeypatch.setenv("MBQ_MODEL", str(ckpt))
    db = tmp_path / "mbq.db"
    r = runner.invoke(app, ["plan", "--budget", "tiny", "--variant", "fp32", "--seeds", "1", "--episodes", "3",
                            "--noise-reps", "2", "--db", str(db)])
    assert r.exit_code == 0, r.output
    assert "6 episodes planned now" in r.output and "rep 1" in r.output
    reg = open_registry(db)
    every = reg.episode_records(noise_rep=None)
    assert sorted((e.seed, e.episode, e.noise_rep) for e in every) == [(1, e, k) for e in range(3) for k in (0, 1)]
    assert len(reg.episode_records()) == 3  # the statistics read rep 0
    reg.close()
    # a rerun plans nothing new: the rep is part of the run's key
    r = runner.invoke(app, ["plan", "--budget", "tiny", "--variant", "fp32", "--seeds", "1", "--episodes", "3",
                            "--noise-reps", "2", "--db", str(db)])
    assert r.exit_code == 0 and "0 episodes planned now" in r.output
    r = runner.invoke(app, ["stats", "variance", "fp32", "--json", "--resamples", "50", "--db", str(db)])
    assert r.exit_code == 0, r.output
    (split,) = json.loads(r.output)["splits"]
    assert (split["n_goals"], split["n_reps"], split["budget"]) == (3, 2, "tiny")
    r = runner.invoke(app, ["stats", "variance", "fp32", "--db", str(db)])
    assert r.exit_code == 0 and "planner noise" in r.output
