"""Batched CEM on an analytic world model whose optimal plan is known (tests/helpers/plan_toy.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mbq.plan import Budget, Latent, cem_plan, last_frame_cost
from helpers.plan_toy import LinearToyModel

A = 10  # normalised model action width: frameskip 5 x 2


def _latents(model, starts, goals):
    img = torch.zeros((len(starts), model.img_size, model.img_size, 3), dtype=torch.uint8)
    z0 = model.encode(img, torch.tensor(starts, dtype=torch.float32))
    zg = model.encode(img, torch.tensor(goals, dtype=torch.float32))
    return z0, zg


def _gens(seeds):
    return [torch.Generator().manual_seed(s) for s in seeds]


def test_cem_finds_the_analytic_optimum():
    model = LinearToyModel()
    starts = np.array([[10.0, 10.0], [50.0, 20.0], [30.0, 50.0]])
    goals = np.array([[22.0, 40.0], [40.0, 35.0], [12.0, 45.0]])
    z0, zg = _latents(model, starts, goals)
    b = Budget("t", goal_H=2, opt_steps=12, max_iter=1, samples=200, topk=20)
    out = cem_plan(model, z0, zg, _gens([1, 2, 3]), b, action_dim=A)
    assert out.actions.shape == (3, 2, A)
    assert list(out.steps_run) == [12, 12, 12] and not out.oracle_stopped.any()
    # Known optimum: the summed raw action over the horizon is (goal - start) / 2 (env step p + 2a).
    raw_sum = model.denormalize_actions(out.actions).sum(dim=1).double().numpy()
    np.testing.assert_allclose(raw_sum, (goals - starts) / 2, atol=0.25)
    end = model.rollout(z0, out.actions).proprio[:, -1].double().numpy() * 64
    assert np.all(np.linalg.norm(end - goals, axis=1) < 0.5)
    # ... and a random plan (the initial mean 0) is far from it.
    assert np.all(np.linalg.norm(starts - goals, axis=1) > 15)


def _reference_cem(model, z0, zg, seed, b):
    """A plain single-episode CEM written from the specification, for comparison."""
    g = torch.Generator().manual_seed(seed)
    mean = torch.zeros(b.goal_H, A)
    std = torch.full((b.goal_H, A), b.var_scale)
    for _ in range(b.opt_steps):
        noise = torch.randn((b.samples - 1, b.goal_H, A), generator=g)
        cand = torch.cat([mean[None], mean[None] + std[None] * noise])
        pred = model.rollout(Latent(z0.visual.expand(b.samples, -1, -1, -1), z0.proprio.expand(b.samples, -1, -1)), cand)
        cost = ((pred.visual[:, -1] - zg.visual[:, -1]) ** 2).mean(dim=(1, 2)) + b.alpha * (
            (pred.proprio[:, -1] - zg.proprio[:, -1]) ** 2
        ).mean(dim=1)
        elite = cand[torch.argsort(cost, stable=True)[: b.topk]]
        mean, std = elite.mean(dim=0), elite.std(dim=0)
    return mean


def test_batched_cem_equals_a_per_episode_reference():
    model = LinearToyModel()
    starts = np.array([[10.0, 10.0], [20.0, 50.0]])
    goals = np.array([[25.0, 30.0], [12.0, 20.0]])
    z0, zg = _latents(model, starts, goals)
    b = Budget("t", goal_H=3, opt_steps=3, max_iter=1, samples=50, topk=7, var_scale=0.7, alpha=2.0)
    out = cem_plan(model, z0, zg, _gens([11, 12]), b, action_dim=A)
    for e, seed in enumerate([11, 12]):
        ref = _reference_cem(
            model, Latent(z0.visual[e : e + 1], z0.proprio[e : e + 1]), Latent(zg.visual[e : e + 1], zg.proprio[e : e + 1]), seed, b
        )
        torch.testing.assert_close(out.actions[e], ref, rtol=1e-5, atol=1e-6)


def test_candidate_zero_is_the_mean():
    """With one elite-defining candidate better than any noisy one, the mean must survive.

    The warm start is the optimum, so candidate 0 (the mean) has cost 0 and is always the best elite;
    a CEM that forgot to include the mean would report a positive best cost.
    """
    model = LinearToyModel()
    starts, goals = np.array([[10.0, 10.0]]), np.array([[20.0, 10.0]])
    z0, zg = _latents(model, starts, goals)
    opt = torch.zeros(1, 1, A)
    opt[0, 0, 0::2] = 1.0  # 5 raw steps of +1 in x: 2 * 5 = 10 pixels
    b = Budget("t", goal_H=1, opt_steps=1, max_iter=1, samples=30, topk=5, var_scale=3.0)
    out = cem_plan(model, z0, zg, _gens([0]), b, action_dim=A, init_mean=opt)
    assert out.final_cost[0] == pytest.approx(0.0, abs=1e-12)


def test_last_frame_cost_uses_only_the_last_frame():
    vis = torch.zeros(4, 3, 2, 5)
    pro = torch.zeros(4, 3, 2)
    vis[:, :2] = 100.0  # earlier frames are far off; they must not count
    vis[1, -1] = 1.0
    pro[2, -1] = 2.0
    goal = Latent(torch.zeros(2, 1, 2, 5), torch.zeros(2, 1, 2))
    c = last_frame_cost(Latent(vis, pro), goal, alpha=0.5, samples=2)
    assert c.shape == (2, 2)
    torch.testing.assert_close(c, torch.tensor([[0.0, 1.0], [0.5 * 4.0, 0.0]]))


def test_oracle_stop_is_per_episode():
    model = LinearToyModel()
    starts = np.array([[10.0, 10.0], [10.0, 40.0]])
    goals = np.array([[18.0, 14.0], [12.0, 44.0]])
    z0, zg = _latents(model, starts, goals)
    b = Budget("t", goal_H=2, opt_steps=6, max_iter=1, samples=60, topk=6)
    calls = []

    def oracle(plans, idx):
        calls.append(list(idx))
        # Episode 1 "succeeds" as soon as it is asked about; episode 0 never does.
        return np.array([i == 1 for i in idx])

    out = cem_plan(model, z0, zg, _gens([5, 6]), b, action_dim=A, oracle=oracle)
    assert list(out.steps_run) == [6, 1]
    assert list(out.oracle_stopped) == [False, True]
    # Asked after every step but the last, and only about episodes still optimising.
    assert calls == [[0, 1], [0], [0], [0], [0]]
    # Episode 0's plan is exactly what it gets alone: another episode's stop does not touch it.
    alone = cem_plan(model, Latent(z0.visual[:1], z0.proprio[:1]), Latent(zg.visual[:1], zg.proprio[:1]), _gens([5]), b,
                     action_dim=A, oracle=lambda p, i: np.zeros(len(i), bool))
    assert torch.equal(alone.actions[0], out.actions[0])
