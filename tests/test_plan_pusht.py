"""Planning PushT through the Task: the true-dynamics model, the executor, the random floor."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mbq.env import pusht as P
from mbq.errors import InputError
from mbq.plan import Budget, EpisodeSpec, plan_episodes, random_policy_episodes
from mbq.plan.oracle import PushTTrueDynamicsModel

TINY = Budget("tiny", goal_H=2, opt_steps=3, max_iter=3, samples=24, topk=4, oracle_stop="none")


def _spec(start, goal, seed):
    return EpisodeSpec.of_task("pusht", np.array(start, float), np.array(goal, float), seed)


def test_oracle_model_rollout_is_the_real_dynamics():
    m = PushTTrueDynamicsModel(img_size=16)
    s = np.array([[250.0, 440.0, 250.0, 300.0, 0.2, 0.0, 0.0], [80.0, 90.0, 400.0, 420.0, 5.0, 10.0, -3.0]])
    z0 = m.encode(torch.from_numpy(P.render_batch(s, 16)), torch.from_numpy(s))
    a = torch.randn(2, 3, 10, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    z = m.rollout(z0, a)
    raw = m.denormalize_actions(a).numpy()
    traj = P.rollout_batch(s, raw)[:, ::5]
    assert z.proprio.shape == (2, 4, 6)
    np.testing.assert_array_equal(z.proprio[:, :, :4].numpy(), traj[:, :, :4].astype(np.float64))
    np.testing.assert_allclose(z.proprio[:, :, 4].numpy(), 60 * np.cos(traj[:, :, 4].astype(np.float64)))
    np.testing.assert_allclose(raw[0, 0], a[0, 0, :2].numpy() * [0.2019, 0.2002] + [-0.0087, 0.0068])
    with pytest.raises(InputError, match="does not show"):
        m.encode(torch.from_numpy(P.render_batch(s, 16))[[1, 0]], torch.from_numpy(s))


def test_the_ceiling_reaches_an_agent_goal_and_is_deterministic():
    # the block far from the agent's path: reaching the goal is moving the agent 40 px
    start = [200.0, 200.0, 380.0, 380.0, 1.0, 0.0, 0.0]
    goal = [240.0, 200.0, 380.0, 380.0, 1.0, 0.0, 0.0]
    far = [100.0, 120.0, 380.0, 100.0, 2.0, 0.0, 0.0]
    specs = [_spec(start, goal, 3), _spec(far, [140.0, 120.0, 380.0, 100.0, 2.0, 0.0, 0.0], 4)]
    m = PushTTrueDynamicsModel(img_size=16)
    res = plan_episodes(m, specs, TINY)
    assert all(r.success for r in res)
    r = res[0]
    assert len(r.final_state_full) == 7 and P.is_success(np.array(r.final_state_full), np.array(goal))
    assert r.final_state == r.final_state_full[:2]
    again = plan_episodes(PushTTrueDynamicsModel(img_size=16), specs[::-1], TINY)[::-1]
    assert [x.final_state_full for x in again] == [x.final_state_full for x in res]
    floor = random_policy_episodes(m, specs, TINY)
    assert len(floor) == 2 and all(len(f.final_state_full) == 7 for f in floor)


def test_specs_are_checked_per_task():
    with pytest.raises(InputError, match="7 finite numbers"):
        _spec([1.0, 2.0], [3.0, 4.0], 1)
    with pytest.raises(InputError, match="outside the walls"):
        _spec([200, 200, 2, 380, 0, 0, 0], [200, 200, 300, 300, 0, 0, 0], 1)
    wall = EpisodeSpec.wall(np.array([10.0, 10.0]), np.array([20.0, 20.0]), 32, 30, 1)
    push = _spec([200, 200, 300, 300, 0, 0, 0], [220, 200, 300, 300, 0, 0, 0], 2)
    with pytest.raises(InputError, match="one world"):
        plan_episodes(PushTTrueDynamicsModel(img_size=16), [wall, push], TINY)


def test_the_encoded_ceiling_is_the_models_latent_of_true_futures():
    from mbq.model import WorldModelNet, get_preset
    from mbq.plan.oracle import PushTEncodedDynamicsModel

    torch.manual_seed(0)
    net = WorldModelNet(get_preset("pusht-tiny")).eval()
    m = PushTEncodedDynamicsModel(net)
    s = np.array([[250.0, 440.0, 250.0, 300.0, 0.2, 0.0, 0.0], [80.0, 90.0, 400.0, 420.0, 5.0, 10.0, -3.0]])
    img = torch.from_numpy(P.render_batch(s, net.img_size))
    z0 = m.encode(img, torch.from_numpy(s))
    with torch.no_grad():
        ref = net.encode(img, torch.from_numpy(P.proprio(s)).float())
    torch.testing.assert_close(z0.visual, ref.visual, rtol=0, atol=0)
    a = torch.randn(2, 3, 10, generator=torch.Generator().manual_seed(0))
    z = m.rollout(z0.expand_batch(2), a.repeat_interleave(2, 0))  # the planner's expanded batch
    last = P.rollout_batch(s, m.denormalize_actions(a.double()).numpy())[:, -1]
    with torch.no_grad():
        want = net.encode(torch.from_numpy(P.render_batch(last, net.img_size)),
                          torch.from_numpy(P.proprio(last)).float())
    assert z.visual.shape[:2] == (4, 4)
    torch.testing.assert_close(z.visual[::2, -1], want.visual[:, 0], rtol=0, atol=0)
    torch.testing.assert_close(z.proprio[1::2, -1], want.proprio[:, 0], rtol=0, atol=0)
    with pytest.raises(InputError, match="only from latents it encoded"):
        m.rollout(type(z0)(z0.visual + 1.0, z0.proprio), a)
