"""Time estimates before planning (mbq/estimate.py): the fallbacks in order, and the lines `mbq plan`
and `mbq study show` print from a real registry."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from typer.testing import CliRunner

from mbq.cli import app
from mbq.estimate import NO_ESTIMATE, estimate_cell, planner_work
from mbq.plan import Budget, get_budget

runner = CliRunner()


def _row(budget, model, variant, n, s):
    return SimpleNamespace(budget=budget, model_hash=model, variant_hash=variant, n_done=n, mean_wall_time_s=s)


def _budget(name, **kw):
    d = dict(goal_H=2, opt_steps=1, max_iter=1, samples=8, topk=2)
    d.update(kw)
    return Budget.from_dict(name, d)


def test_the_closest_measurement_wins():
    b = _budget("t")
    rows = [_row("t", "m1", "v1", 4, 1.0), _row("t", "m1", "v2", 4, 3.0), _row("t", "m2", "v1", 2, 10.0),
            _row("t", "m1", "v3", 0, None)]
    e = estimate_cell(rows, b, model_hash="m1", variant_hash="v1")
    assert (e.seconds_per_episode, e.n_measured, e.rough) == (1.0, 4, False)
    assert e.basis == "same budget, model and variant"
    e = estimate_cell(rows, b, model_hash="m1", variant_hash="v9")  # another variant of that model
    assert (e.seconds_per_episode, e.n_measured) == (2.0, 8)
    e = estimate_cell(rows, b, model_hash="m9", variant_hash="v1")  # another model: every run at t
    assert e.seconds_per_episode == pytest.approx((4 * 1 + 4 * 3 + 2 * 10) / 10) and e.n_measured == 10
    assert "other models" in e.basis


def test_another_budget_is_scaled_by_the_planner_work_and_labelled_rough():
    b = _budget("big", max_iter=4, samples=16)  # 8x the work of "small"
    small = _budget("small")
    rows = [_row("small", "m", "v", 5, 0.5)]
    e = estimate_cell(rows, b, model_hash="m", variant_hash="v", budgets={"small": small})
    assert e.rough and e.seconds_per_episode == pytest.approx(0.5 * planner_work(b) / planner_work(small))
    assert e.seconds_per_episode == pytest.approx(4.0)
    assert e.describe().startswith("rough estimate:") and "budget small" in e.describe()
    # a built-in budget's settings are known without being passed in
    e = estimate_cell([_row("bA", "m", "v", 3, 2.0)], b)
    assert e.rough and e.seconds_per_episode == pytest.approx(2.0 * planner_work(b) / planner_work(get_budget("bA")))
    # an unknown user budget cannot be scaled from, nor can nothing
    assert estimate_cell([_row("mine", "m", "v", 3, 2.0)], b) is None
    assert estimate_cell([], b) is None


def test_plan_and_study_show_print_the_estimate(tmp_path):
    from helpers.study_tiny import make_tiny_study

    study = make_tiny_study(tmp_path)
    db = tmp_path / "r.db"
    r = runner.invoke(app, ["study", "show", str(study), "--db", str(db)])
    assert r.exit_code == 0, r.output
    assert NO_ESTIMATE in " ".join(r.output.split())
    (tmp_path / "b.toml").write_text("[budgets.t1]\ngoal_H = 2\nopt_steps = 1\nmax_iter = 1\nsamples = 8\ntopk = 2\n")
    args = ["plan", "-b", "t1", "-v", "fp32", "--seed", "1", "-n", "2", "--model", str(tmp_path / "tiny-model"),
            "--budgets", str(tmp_path / "b.toml"), "--db", str(db)]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    # nothing was stored before this plan: the model's own time is projected from its FLOPs
    assert "projected from this model's rollout FLOPs" in " ".join(r.output.split())
    r = runner.invoke(app, [*args[:6], "2", *args[7:]])  # seed 2: the registry now knows t1's speed
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    assert "estimate: 2 episodes x" in text and "mean of 2 episodes stored, same budget" in text, text
    r = runner.invoke(app, ["study", "show", str(study), "--db", str(db)])
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    # 16 episodes, 4 stored (fp32/t1 seeds 1 and 2); t2's 4 episodes are scaled from t1 (2x the work)
    assert "estimate: 12 of the 12 episodes to plan take about" in text, text
    assert "episodes same budget and model, other variants" in text
    assert "rough: 4 of them are scaled from another budget" in text
