"""The judging rules of a budget: where success is judged (success_at) and the oracle stop modes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import mbq.plan.mpc as mpc
from mbq.plan import Budget, EpisodeSpec, Latent, cem_plan, plan_episodes
from helpers.plan_toy import LinearToyModel


def _spec(start, goal, seed=0):
    return EpisodeSpec.wall(np.array(start, float), np.array(goal, float), 32, 30, seed)


def _scripted(direction):
    """Every executed env step moves the dot by 2 * direction, whatever CEM picks (see test_plan_mpc)."""
    return LinearToyModel(act_mean=direction, act_std=(1e-6, 1e-6))


def test_passing_through_the_goal_counts_at_any_step_but_not_at_iteration_end():
    model = _scripted((1.0, 0.0))  # +2 px in x per env step
    spec = _spec((10, 20), (18, 20))  # x = 14 after 2 steps (4 px from the goal), then on to the wall
    kw = dict(goal_H=2, opt_steps=1, max_iter=1, samples=8, topk=2)
    (anyst,) = plan_episodes(model, [spec], Budget("a", **kw, success_at="any_step"))
    (end,) = plan_episodes(model, [spec], Budget("e", **kw, success_at="iteration_end"))
    assert anyst.success and anyst.success_step == 2 and anyst.final_dist < 4.5
    assert not end.success and end.success_step is None
    # measured where success is judged: the state after the iteration's 10 env steps, at the wall
    assert end.env_steps == 10 and end.final_state[0] > 26 and end.final_dist > 4.5


def test_success_at_an_iteration_end_holds_the_episode_still():
    model = _scripted((0.0, 1.0))  # +2 px in y per env step; 5 env steps per iteration (goal_H 1)
    specs = [_spec((10, 10), (10, 30)), _spec((10, 10), (10, 16))]
    (r, passed) = plan_episodes(model, specs, Budget("e", goal_H=1, opt_steps=1, max_iter=3, samples=8, topk=2))
    # y = 20 after iteration 1, 30 after iteration 2: success there, then not planned or moved again
    assert (r.success, r.success_step, r.mpc_iters, r.env_steps) == (True, 10, 2, 10)
    assert r.final_state == pytest.approx((10.0, 30.0), abs=1e-4)
    # y = 12 at step 1 (inside the radius) but 20 at the iteration's end: judged 4 px away, a success
    assert (passed.success, passed.success_step, passed.mpc_iters) == (True, 5, 1)
    assert passed.final_dist == pytest.approx(4.0, abs=1e-4)


def _spy(monkeypatch):
    """Record what plan_episodes hands CEM and how often it runs the real environment's success test."""
    seen = {"oracles": [], "groups": [], "simulate": 0}
    real_cem, real_sim = mpc.cem_plan, mpc._execute

    def cem_spy(*a, **k):
        seen["oracles"].append(k.get("oracle"))
        seen["groups"].append(k.get("groups"))
        return real_cem(*a, **k)

    def sim_spy(*a, **k):
        seen["simulate"] += 1
        return real_sim(*a, **k)

    monkeypatch.setattr(mpc, "cem_plan", cem_spy)
    monkeypatch.setattr(mpc, "_execute", sim_spy)
    return seen


def test_without_an_oracle_the_planner_never_runs_the_true_environment_inside_cem(monkeypatch):
    seen = _spy(monkeypatch)
    specs = [_spec((10, 10), (24, 30), 1), _spec((20, 50), (12, 22), 2), _spec((8, 40), (26, 12), 3)]
    res = plan_episodes(LinearToyModel(), specs, Budget("n", goal_H=3, opt_steps=4, max_iter=3, samples=32, topk=4))
    iters = len(seen["oracles"])
    assert iters >= 1 and seen["oracles"] == [None] * iters
    assert seen["simulate"] == iters  # once per MPC iteration: the execution of the chosen plans, nothing else
    assert all(r.cem_steps == r.mpc_iters * 4 for r in res)  # no early stop
    # the same episodes with the per-episode oracle do consult the environment inside CEM
    seen2 = _spy(monkeypatch)
    plan_episodes(LinearToyModel(), specs, Budget("o", goal_H=3, opt_steps=4, max_iter=3, samples=32, topk=4,
                                                  oracle_stop="episode"))
    assert all(o is not None for o in seen2["oracles"]) and seen2["simulate"] > len(seen2["oracles"])


def _latents(model, starts, goals):
    img = torch.zeros((len(starts), model.img_size, model.img_size, 3), dtype=torch.uint8)
    return (model.encode(img, torch.tensor(starts, dtype=torch.float32)),
            model.encode(img, torch.tensor(goals, dtype=torch.float32)))


def test_batch_stop_fires_exactly_when_every_episode_of_the_batch_succeeds():
    model = LinearToyModel()
    starts = np.array([[10.0, 10.0], [10.0, 40.0], [20.0, 20.0], [12.0, 30.0]])
    z0, zg = _latents(model, starts, starts + 4.0)
    b = Budget("t", goal_H=2, opt_steps=6, max_iter=1, samples=20, topk=4)
    # scripted success of each episode's mean plan at each check (rows: check 0, 1, 2, ...)
    table = {0: [True, False, True, False], 1: [False, True, True, False], 2: [True, True, True, False]}
    calls = []

    def oracle(plans, idx):
        step = len(calls)
        calls.append(list(idx))
        row = table.get(step, [True, True, True, False])
        return np.array([row[i] for i in idx])

    gens = [torch.Generator().manual_seed(s) for s in (1, 2, 3, 4)]
    out = cem_plan(model, z0, zg, gens, b, action_dim=10, oracle=oracle, groups=[0, 0, 1, 2])
    # batch 0 (episodes 0, 1): both succeed together only at check 2, after 3 steps; each alone
    # earlier (0 at check 0, 1 at check 1) does not stop it. Batch 1 (episode 2) stops after step 1.
    # Batch 2 (episode 3) never succeeds and runs every step.
    assert list(out.steps_run) == [3, 3, 1, 6]
    assert list(out.oracle_stopped) == [True, True, True, False]
    assert calls == [[0, 1, 2, 3], [0, 1, 3], [0, 1, 3], [3], [3]]
    # without groups the same answers stop each episode at its first success
    calls.clear()
    gens = [torch.Generator().manual_seed(s) for s in (1, 2, 3, 4)]
    per = cem_plan(model, z0, zg, gens, b, action_dim=10, oracle=oracle)
    assert list(per.steps_run) == [1, 2, 1, 6]


def test_batch_stop_in_the_planner_waits_for_the_whole_batch(monkeypatch):
    # episodes 0, 1 are easy; episode 2 cannot reach its goal in one 3-action plan (other room)
    specs = [_spec((10, 10), (20, 16), 1), _spec((20, 50), (14, 44), 2), _spec((10, 10), (50, 50), 3)]
    kw = dict(goal_H=3, opt_steps=5, max_iter=1, samples=48, topk=6)
    model = LinearToyModel()
    one = plan_episodes(model, specs, Budget("b", **kw, oracle_stop="batch"))
    assert [r.cem_steps for r in one] == [5, 5, 5]  # episode 2 never succeeds: nobody stops early
    split = plan_episodes(model, specs, Budget("b", **kw, oracle_stop="batch"), batches=[0, 0, 1])
    per = plan_episodes(model, specs, Budget("e", **kw, oracle_stop="episode"))
    assert split[2].cem_steps == 5 and split[0].cem_steps == split[1].cem_steps < 5
    assert per[0].cem_steps < 5 and per[1].cem_steps < 5
    seen = _spy(monkeypatch)
    plan_episodes(model, specs, Budget("b", **kw, oracle_stop="batch"), batches=["x", "x", "y"])
    assert [list(g) for g in seen["groups"]] == [[0, 0, 1]]
    with pytest.raises(ValueError, match="batch labels"):
        plan_episodes(model, specs, Budget("b", **kw, oracle_stop="batch"), batches=[0, 1])
