"""MPC over the real Wall environment: latching, the success mask, signals, callbacks, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mbq.env import render_batch, step_batch
from mbq.errors import ConfigError, InputError
from mbq.plan import Budget, EpisodeSpec, batch_visual_divergence, episode_noise_seed, plan_episodes
from mbq.records import SIGNALS
from helpers.plan_toy import LinearToyModel


def _spec(start, goal, seed=0):
    return EpisodeSpec.wall(np.array(start, float), np.array(goal, float), 32, 30, seed)


def _scripted(direction):
    """A toy whose executed raw actions are (almost exactly) `direction` whatever CEM picks.

    denormalize = a * 1e-6 + direction, so every env step moves by 2 * direction.
    """
    return LinearToyModel(act_mean=direction, act_std=(1e-6, 1e-6))


def test_success_latches_mid_plan_and_the_episode_holds_still():
    model = _scripted((0.0, 1.0))  # +2 pixels in y per env step
    specs = [
        _spec((10, 10), (10, 16)),  # y = 12 after step 1: distance 4 < 4.5, in iteration 1
        _spec((10, 10), (10, 36)),  # y = 32 after step 11: iteration 3
        _spec((10, 10), (25, 55)),  # never: y reaches 40, x stays 10
    ]
    b = Budget("t", goal_H=1, opt_steps=1, max_iter=3, samples=8, topk=2, success_at="any_step")
    done = []
    res = plan_episodes(model, specs, b, on_episode_done=lambda i, r: done.append(i))
    assert done == [0, 1, 2]  # each reported as soon as it finished
    r0, r1, r2 = res
    assert (r0.success, r0.success_step, r0.env_steps, r0.mpc_iters) == (True, 1, 1, 1)
    assert r0.final_state == pytest.approx((10.0, 12.0), abs=1e-4)  # stayed put after step 1
    assert (r1.success, r1.success_step, r1.env_steps, r1.mpc_iters) == (True, 11, 11, 3)
    assert r1.final_state == pytest.approx((10.0, 32.0), abs=1e-4)
    assert (r2.success, r2.success_step, r2.env_steps, r2.mpc_iters) == (False, None, 15, 3)
    assert r2.final_state == pytest.approx((10.0, 40.0), abs=1e-4)
    for r, s in zip(res, specs):
        assert r.init_dist == pytest.approx(s.init_dist)
        assert r.final_dist == pytest.approx(math.dist(r.final_state, s.goal))
        assert r.forward_passes == r.cem_steps * b.samples * b.goal_H
        assert r.cem_steps == r.mpc_iters * b.opt_steps
    # The toy is exact here, so the open-loop replay of the executed actions (held steps replayed as
    # the zero action) lands on the real final state: the divergence is ~0. Replaying the planned
    # actions instead of the held ones would put episode 0 at y = 20 and give a large divergence.
    for r in res:
        assert r.signals["div_proprio_emb"] < 1e-4 and r.signals["div_visual_emb"] < 1e-4


def test_success_counts_at_any_step_even_if_the_plan_would_leave():
    model = _scripted((1.0, 0.0))  # +2 px in x per step; a 10-step plan overshoots a goal 8 px away
    spec = _spec((10, 20), (18, 20))
    b = Budget("t", goal_H=2, opt_steps=1, max_iter=2, samples=8, topk=2, success_at="any_step")
    (r,) = plan_episodes(model, [spec], b)
    assert r.success and r.success_step == 2 and r.env_steps == 2 and r.mpc_iters == 1
    assert r.final_state == pytest.approx((14.0, 20.0), abs=1e-4)
    # Without latching the dot would have ended at x = 30 (against the wall): |30 - 18| > 4.5.
    free = np.array([[10.0, 20.0]])
    for _ in range(10):
        free = step_batch(free, np.array([[1.0, 0.0]]), 32, 30)
    assert np.linalg.norm(free[0] - spec.goal) > 4.5


def test_planning_reaches_goals_with_the_exact_toy_and_the_oracle_cuts_work():
    model = LinearToyModel()
    specs = [_spec((10, 10), (24, 30), 1), _spec((20, 50), (12, 22), 2), _spec((8, 40), (26, 12), 3)]
    b = Budget("t", goal_H=3, opt_steps=4, max_iter=3, samples=64, topk=8, oracle_stop="episode")
    res = plan_episodes(model, specs, b)
    assert all(r.success for r in res)
    assert all(r.final_dist < 4.5 for r in res)
    no_oracle = plan_episodes(model, specs, Budget("u", goal_H=3, opt_steps=4, max_iter=3, samples=64, topk=8, oracle_stop="none"))
    assert sum(r.cem_steps for r in res) < sum(r.cem_steps for r in no_oracle)


def test_signals_and_reference_encoder():
    model = LinearToyModel()
    specs = [_spec((10, 10), (24, 30), 1), _spec((20, 50), (12, 22), 2)]
    b = Budget("t", goal_H=2, opt_steps=2, max_iter=1, samples=16, topk=4)
    res = plan_episodes(model, specs, b)
    for r in res:
        assert set(r.signals) == set(SIGNALS)
        assert math.isnan(r.signals["div_visual_emb_fpenc"])
        assert r.div_visual_sq == pytest.approx(r.signals["div_visual_emb"] ** 2)
        # visual_dist is the mean absolute pixel difference of the final and goal renders
        fin = render_batch(np.array([r.final_state]), model.img_size, 32, 30).astype(float)
    goal_img = render_batch(np.array([specs[-1].goal]), model.img_size, 32, 30).astype(float)
    assert res[-1].signals["visual_dist"] == pytest.approx(np.abs(fin - goal_img).mean())
    assert 0 <= res[-1].signals["visual_dist"] <= 255
    # the batch Frobenius norm of the original: sqrt of the summed squared per-episode norms
    assert batch_visual_divergence(res) == pytest.approx(math.sqrt(sum(r.signals["div_visual_emb"] ** 2 for r in res)))
    # The reference model's encoder on the real final observation: with the planning model itself as
    # the reference, the fp-encoder divergence equals the plain one.
    ref = plan_episodes(model, specs, b, reference_model=LinearToyModel())
    for a, r in zip(res, ref):
        assert r.signals["div_visual_emb_fpenc"] == pytest.approx(a.signals["div_visual_emb"], abs=1e-9)


def test_episode_noise_seed_is_a_stable_hash():
    s = episode_noise_seed("wall", 1, 0)
    assert s == episode_noise_seed("wall", 1, 0) and 0 <= s < 2**63
    assert len({episode_noise_seed(g, seed, e) for g in ("wall", "wall2") for seed in (1, 2) for e in range(5)}) == 20
    # pinned: changing the derivation would silently change every stored study
    assert s == 5720557620158888291


def test_errors():
    model = LinearToyModel()
    with pytest.raises(ConfigError, match="frameskip"):
        plan_episodes(model, [_spec((10, 10), (20, 20))], Budget("t", goal_H=1, opt_steps=1, max_iter=1, frameskip=4))
    assert plan_episodes(model, [], Budget("t", goal_H=1, opt_steps=1, max_iter=1)) == []
    with pytest.raises(InputError):
        _spec((32, 10), (20, 20))  # inside the wall
    with pytest.raises(InputError):
        _spec((10, 10), (np.nan, 20))
    with pytest.raises(InputError):
        EpisodeSpec.wall(np.array([10.0, 10.0]), np.array([20.0, 20.0]), 32, 30, -1)


def test_random_policy_floor_latches_like_the_planner():
    from mbq.plan import random_policy_episodes

    model = _scripted((0.0, 1.0))
    specs = [_spec((10, 10), (10, 16)), _spec((10, 10), (10, 36)), _spec((10, 10), (25, 55))]
    b = Budget("t", goal_H=1, opt_steps=1, max_iter=3, samples=8, topk=2, success_at="any_step")
    # judged at iteration ends (every 5 steps: y = 20, 30, 40) instead: 16 at y = 20, 36 at y = 40
    ends = random_policy_episodes(model, specs, Budget("t", goal_H=1, opt_steps=1, max_iter=3, samples=8, topk=2))
    assert [(r.success, r.success_step, r.env_steps) for r in ends] == [(True, 5, 5), (True, 15, 15), (False, None, 15)]
    r0, r1, r2 = random_policy_episodes(model, specs, b)
    assert (r0.success, r0.env_steps, r0.mpc_iters) == (True, 1, 1)
    assert (r1.success, r1.env_steps, r1.mpc_iters) == (True, 11, 3)
    assert (r2.success, r2.env_steps, r2.mpc_iters, r2.success_step) == (False, 15, 3, None)
    assert r2.final_state == pytest.approx((10.0, 40.0), abs=1e-4)
    assert all(r.forward_passes == 0 and math.isnan(r.signals["div_visual_emb"]) for r in (r0, r1, r2))
    # deterministic per episode, whatever the batch
    toy = LinearToyModel()
    specs = [_spec((10, 10), (24, 30), 1), _spec((20, 50), (12, 22), 2)]
    a = random_policy_episodes(toy, specs, b)
    c = random_policy_episodes(toy, specs[::-1], b)[::-1]
    assert [x.final_state for x in a] == [x.final_state for x in c]
    assert a[0].final_state != a[1].final_state


def test_batched_execution_matches_a_step_by_step_loop():
    """_simulate (batched, latching) against a plain per-episode loop over the single-env rule."""
    from mbq.plan.mpc import _simulate

    rng = np.random.default_rng(0)
    n, t = 12, 30
    starts = np.column_stack([rng.uniform(8, 25, n), rng.uniform(8, 56, n)])
    goals = starts + rng.normal(0, 8, (n, 2))
    goals = np.clip(goals, 6, 26)
    raw = rng.normal(0, 1.0, (n, t, 2))
    ok, step_at, final = _simulate(starts, raw, goals, np.full(n, 32), np.full(n, 30))
    for i in range(n):
        s, hit = starts[i].copy(), None
        for k in range(t):
            s = step_batch(s[None], raw[i, k][None], 32, 30)[0]
            if np.linalg.norm(s - goals[i]) < 4.5:
                hit = k + 1
                break
        assert ok[i] == (hit is not None)
        assert step_at[i] == (hit if hit is not None else t)
        np.testing.assert_array_equal(final[i], s)
    assert 0 < ok.sum() < n  # both kinds occur
    # judged every 5 steps only: success exactly where a multiple-of-5 step is within the radius
    ok5, step5, final5 = _simulate(starts, raw, goals, np.full(n, 32), np.full(n, 30), 5)
    for i in range(n):
        s, hit = starts[i].copy(), None
        for k in range(t):
            s = step_batch(s[None], raw[i, k][None], 32, 30)[0]
            if (k + 1) % 5 == 0 and np.linalg.norm(s - goals[i]) < 4.5:
                hit = k + 1
                break
        assert (ok5[i], step5[i]) == (hit is not None, hit if hit is not None else t)
        np.testing.assert_array_equal(final5[i], s)
    assert ok5.sum() < ok.sum()  # some states passed through the radius between two tests


def test_training_mode_is_restored_and_reference_shape_is_checked():
    from mbq.model import build_model

    model = build_model("tiny", seed=1)
    model.train()
    b = Budget("t", goal_H=1, opt_steps=1, max_iter=1, samples=8, topk=2)
    plan_episodes(model, [_spec((10, 10), (40, 50))], b)
    assert model.training
    with pytest.raises(ConfigError, match="reference model"):
        plan_episodes(model, [_spec((10, 10), (40, 50))], b, reference_model=LinearToyModel(img_size=16))
