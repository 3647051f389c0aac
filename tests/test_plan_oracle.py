"""The true-dynamics world model (the planner's ceiling) through the real planner."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mbq.env import rollout_batch
from mbq.errors import InputError
from mbq.model import build_model
from mbq.plan import Budget, EpisodeSpec, plan_episodes
from mbq.plan.oracle import TrueDynamicsModel

REF = build_model("tiny", seed=0)


def test_its_rollout_is_the_environment_every_frameskip_steps():
    oracle = TrueDynamicsModel(REF)
    g = torch.Generator().manual_seed(0)
    actions = torch.randn(6, 3, REF.frameskip * REF.action_dim, generator=g)
    starts = np.array([[10.0, 10.0], [20.0, 50.0], [28.0, 30.0], [40.0, 12.0], [55.0, 55.0], [26.5, 40.0]])
    z0 = oracle._latent(torch.from_numpy(starts)[:, None])
    out = oracle.rollout(z0, actions)
    truth = rollout_batch(starts, REF.denormalize_actions(actions).double().numpy())[:, :: REF.frameskip]
    assert out.proprio.shape == (6, 4, 2) and out.visual.abs().sum() == 0
    np.testing.assert_allclose(out.proprio.numpy(), truth, rtol=0, atol=1e-5)


def test_it_plans_through_the_door_when_the_goal_is_just_beyond_it():
    oracle = TrueDynamicsModel(REF)
    spec = EpisodeSpec.wall(start=np.array([24.0, 30.0]), goal=np.array([40.0, 30.0]), wall_x=32, door_y=30, noise_seed=7)
    budget = Budget("t", goal_H=3, opt_steps=4, max_iter=3, samples=64, topk=8)
    (r,) = plan_episodes(oracle, [spec], budget)
    assert r.success and r.final_dist < 4.5


def test_an_episode_of_another_layout_is_refused():
    oracle = TrueDynamicsModel(REF)
    spec = EpisodeSpec.wall(start=np.array([20.0, 30.0]), goal=np.array([50.0, 20.0]), wall_x=40, door_y=20, noise_seed=1)
    with pytest.raises(InputError, match="layout W=32, D=30"):
        plan_episodes(oracle, [spec], Budget("t", goal_H=2, opt_steps=1, max_iter=1, samples=16, topk=4))
