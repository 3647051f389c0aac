"""PushT: the checkable facts of ../shared/reference/pusht.md section 10, determinism, check_env."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pymunk
import pytest
from gymnasium.utils.env_checker import check_env

from mbq.env import PUSHT_ENV_ID
from mbq.env import pusht as P
from mbq.errors import InputError

REST = np.array([100.0, 100.0, 300.0, 300.0, 1.0, 0.0, 0.0])  # agent far from the block


def test_fact1_zero_action_at_rest_changes_nothing():
    w = P.PushTWorlds(REST[None])
    assert w.states[0].tolist() == REST.astype(np.float32).tolist()
    for _ in range(3):
        assert w.step([[0.0, 0.0]])[0].tolist() == REST.astype(np.float32).tolist()


def test_fact2_one_step_from_rest():
    s = P.PushTWorlds(REST[None]).step([[0.1, 0.0]])[0]
    assert s[0] - 100.0 == pytest.approx(2.957, abs=5e-4)
    assert s[5] == pytest.approx(37.41, abs=5e-3) and s[1] == 100.0 and s[6] == 0.0
    assert s[2:5].tolist() == REST[2:5].astype(np.float32).tolist()


def test_fact2_repeated_action_settles_and_moving_agent_drifts():
    w = P.PushTWorlds(REST[None])
    xs = [w.step([[0.1, 0.0]])[0, 0] for _ in range(40)]
    assert xs[-1] - xs[-2] == pytest.approx(4.07, abs=0.01)  # 0.407 x the 10 px offset per step
    moving = REST.copy()
    moving[5] = 50.0
    w = P.PushTWorlds(moving[None])
    x0 = w.states[0, 0]
    assert x0 == pytest.approx(100.5)  # applying the state adds one substep of 0.01 s
    assert w.step([[0.0, 0.0]])[0, 0] - x0 == pytest.approx(1.50, abs=5e-3)


def test_fact3_a_step_is_ten_substeps_with_the_target_fixed():
    """Replays the PD law by hand in a bare pymunk body: 10 substeps of 0.01 s, target from the start."""
    s = P.PushTWorlds(REST[None]).step([[0.3, -0.2]])[0]
    space = pymunk.Space()
    body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
    body.position = (100.0, 100.0)
    space.add(body, pymunk.Circle(body, 15))
    space.step(0.01)  # applying the state
    target = (100.0 + 30.0, 100.0 - 20.0)
    for _ in range(10):
        p, v = body.position, body.velocity
        acc = (100 * (target[0] - p.x) + 20 * (0 - v.x), 100 * (target[1] - p.y) + 20 * (0 - v.y))
        body.velocity = (v.x + acc[0] * 0.01, v.y + acc[1] * 0.01)
        space.step(0.01)
    want = np.array([body.position.x, body.position.y, body.velocity.x, body.velocity.y], dtype=np.float32)
    assert P.proprio(s).tolist() == want.tolist()


def test_fact4_block_body():
    space, agent, block = P._build_space()
    assert block.mass == 1.0 and block.moment == 3000.0
    assert tuple(block.center_of_gravity) == (0.0, 45.0)
    polys = [s for s in space.shapes if isinstance(s, pymunk.Poly)]
    assert sum(p.area for p in polys) == pytest.approx(6300.0)
    assert all(s.friction == 0.0 and s.elasticity == 0.0 for s in space.shapes)
    assert agent.body_type == pymunk.Body.KINEMATIC
    assert [s.radius for s in space.shapes if isinstance(s, pymunk.Circle)] == [15.0]


@pytest.mark.parametrize("theta", [0.0, 0.7, 2.0, 3.9, 6.2])
def test_fact5_block_origin_lands_on_the_requested_point(theta):
    st = np.array([450.0, 60.0, 211.25, 287.5, theta, 0.0, 0.0])
    s = P.apply_states(st)
    assert s[2] == np.float32(211.25) and s[3] == np.float32(287.5)
    assert s[4] == pytest.approx(theta, abs=1e-6)


def test_fact6_agent_passes_walls_block_does_not_and_stops():
    w = P.PushTWorlds(np.array([[30.0, 250.0, 300.0, 300.0, 0.0, 0.0, 0.0]]))
    for _ in range(10):
        s = w.step([[-0.5, 0.0]])[0]
    assert s[0] < 0.0  # through the left wall
    # the agent walks to y = 125, driving the block (stem down, agent below) up into the top wall: without
    # the wall its origin would end at 125 - 15 - 120 = -10; the wall (surface y = 7) holds it
    w = P.PushTWorlds(np.array([[250.0, 200.0, 250.0, 30.0, 0.0, 0.0, 0.0]]))
    for _ in range(12):
        s = w.states[0]
        w.step([[0.0, (125.0 - s[1]) / 100.0]])
    s = w.states[0]
    assert s[1] == pytest.approx(125.0, abs=0.1)
    assert 5.0 < s[3] < 8.0 and abs(s[2] - 250.0) > 10.0  # held at the wall and squeezed sideways
    # in open space: push the block up, then back off; once contact ends the block has no velocity
    w = P.PushTWorlds(np.array([[250.0, 440.0, 250.0, 300.0, 0.0, 0.0, 0.0]]))
    for _ in range(4):
        w.step([[0.0, -0.3]])
    assert w.states[0, 3] < 290.0 and np.abs(w.block_velocities()[0]).max() > 0.0  # pushed, moving
    for _ in range(6):
        w.step([[0.0, 0.3]])
    before = w.states[0, 2:5].copy()
    assert w.step([[0.0, 0.3]])[0, 2:5].tolist() == before.tolist()
    assert w.block_velocities()[0].tolist() == [0.0, 0.0, 0.0]


def test_fact7_state_and_proprio_layout():
    st = np.array([200.0, 210.0, 300.0, 310.0, -6.5957, 3.0, -4.0])
    s = P.apply_states(st)
    assert s.dtype == np.float32 and s.shape == (7,)
    assert 0.0 <= s[4] < 2 * math.pi and s[4] == pytest.approx((-6.5957) % (2 * math.pi), abs=1e-6)
    assert P.proprio(s).tolist() == [s[0], s[1], s[5], s[6]]
    # an angle a hair below 2 pi must not round up to float32(2 pi)
    near = P.apply_states(np.array([100.0, 100.0, 300.0, 300.0, 2 * math.pi - 1e-9, 0.0, 0.0]))
    assert near[4] < 2 * math.pi


def test_fact8_goal_pose_coverage_and_env_reward():
    goal = np.array([100.0, 100.0, 256.0, 256.0, math.pi / 4, 0.0, 0.0])
    assert P.coverage(goal) == pytest.approx(1.0, abs=1e-12)
    assert P.reward(goal) == 1.0
    assert P.coverage(np.array([100.0, 100.0, 256.0 + 60.0, 256.0, math.pi / 4, 0, 0])) < 0.9
    env = P.PushTEnv()
    env.reset(options={"state": goal})
    _, reward, terminated, truncated, info = env.step(np.zeros(2, np.float32))
    assert reward == 1.0 and terminated is False and truncated is False and info["coverage"] == pytest.approx(1.0)


def test_coverage_matches_a_pixel_count():
    st = np.array([0.0, 0.0, 300.0, 240.0, 1.1, 0.0, 0.0])
    yy, xx = np.mgrid[0:512:0.5, 0:512:0.5] + 0.25
    g = P._t_masks(xx, yy, *P.GOAL_POSE)
    b = P._t_masks(xx, yy, st[2], st[3], st[4])
    counted = ((g[0] | g[2]) & (b[0] | b[2])).sum() * 0.25 / 6300.0
    assert P.coverage(st) == pytest.approx(counted, abs=3e-3) and 0.05 < counted < 0.95


def test_fact9_success_thresholds():
    g = np.array([100.0, 100.0, 300.0, 300.0, 1.0, 0.0, 0.0])
    c = g.copy()
    c[0] += 19.99
    c[4] += math.pi / 9 - 1e-9
    assert P.is_success(c, g)
    c20 = g.copy()
    c20[0] += 20.0
    assert not P.is_success(c20, g)
    c_ang = g.copy()
    c_ang[4] += math.pi / 9
    assert not P.is_success(c_ang, g)
    a, b = g.copy(), g.copy()
    a[4], b[4] = 0.1, 2 * math.pi - 0.1
    d = abs(a[4] - b[4])
    assert min(d, 2 * math.pi - d) == pytest.approx(0.2)
    assert P.is_success(a, b)
    # the four-number norm joins agent and block: the agent far away fails
    far = g.copy()
    far[1] += 30.0
    assert not P.is_success(far, g)
    # the original's quirk: a raw goal angle beyond 2 pi makes 2 pi - d negative, the test passes
    raw = g.copy()
    raw[4] = -11.9561
    cur = g.copy()
    cur[4] = 3.0
    assert P.is_success(cur, raw)


def test_fact10_render():
    img = P.render_batch(np.array([[60.0, 60.0, 400.0, 120.0, 0.3, 0.0, 0.0]]), 224)[0]
    assert img.shape == (224, 224, 3) and img.dtype == np.uint8
    assert img[112 - 40, 40].tolist() == [255, 255, 255]  # background
    centre = int(round(256 / 512 * 224))
    assert img[centre + 10, centre].tolist() == [144, 238, 144]  # inside the goal T's stem, at the fixed pose
    ax = int(60 / 512 * 224)
    assert img[ax, ax].tolist() == [78, 126, 255]  # the agent's inner disk
    assert img[1, 112].tolist() != [255, 255, 255]  # the top wall
    # the goal T is scenery: it is the same whatever the block's state
    other = P.render_batch(np.array([[460.0, 460.0, 120.0, 420.0, 2.0, 0.0, 0.0]]), 224)[0]
    assert other[centre + 10, centre].tolist() == [144, 238, 144]
    small = P.render_batch(np.tile(REST, (3, 1)), 32)
    assert small.shape == (3, 32, 32, 3) and np.array_equal(small[0], small[2])


def test_fact11_random_draws():
    assert P.reset_state(0)[:4].tolist() == [222, 97, 217, 292]
    assert P.reset_state(0)[4] == pytest.approx(3.0080, abs=1e-4)
    s, g = P.sample_start_goal(1)
    assert s[:4].tolist() == [87, 285, 172, 355] and s[4] == pytest.approx(-6.5957, abs=1e-4)
    assert g[:4].tolist() == [121, 287, 381, 278] and g[4] == pytest.approx(-11.9561, abs=1e-4)
    env = P.PushTEnv()
    _, info = env.reset(seed=0)
    assert info["state"][:4].tolist() == [222, 97, 217, 292]


def test_fact12_normalised_action_offset():
    """a_n commands an offset of 100 (a_n std + mean) px: the dataset statistics turn into env actions."""
    a_n = np.array([[1.0, -2.0]])
    raw = P.denormalize_actions(a_n)  # the original's fixed statistics by default
    mean, std = np.array([-0.0087, 0.0068]), np.array([0.2019, 0.2002])
    np.testing.assert_allclose(100 * raw, 100 * (a_n * std + mean))
    s = P.PushTWorlds(REST[None])
    target_offset = 100 * raw[0]
    # one step from rest covers 29.57 % of the commanded offset on each axis
    out = s.step(raw)[0]
    np.testing.assert_allclose(out[:2] - REST[:2], 0.2957 * target_offset, rtol=2e-3)


def test_determinism_in_a_fresh_process():
    code = (
        "import numpy as np; from mbq.env.pusht import rollout_batch; "
        "rng = np.random.default_rng(3); "
        "s = np.array([[250., 440., 250., 300., 0.2, 0., 0.], [80., 90., 400., 420., 5.0, 10., -3.]]); "
        "a = rng.normal(0, 0.3, size=(2, 30, 2)); a[0, :, 1] -= 0.3; "
        "print(rollout_batch(s, a).tobytes().hex())"
    )
    outs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout for _ in range(2)}
    rng = np.random.default_rng(3)
    s = np.array([[250.0, 440.0, 250.0, 300.0, 0.2, 0.0, 0.0], [80.0, 90.0, 400.0, 420.0, 5.0, 10.0, -3.0]])
    a = rng.normal(0, 0.3, size=(2, 30, 2))
    a[0, :, 1] -= 0.3
    traj = P.rollout_batch(s, a)
    assert outs == {traj.tobytes().hex() + "\n"}
    assert traj[0, -1, 3] < 290.0  # the first episode did push the block
    # a batch and its members alone agree bit for bit
    assert np.array_equal(P.rollout_batch(s[1:], a[1:])[0], traj[1])


def test_env_trajectory_equals_batched_rollout():
    s = np.array([250.0, 440.0, 250.0, 300.0, 0.2, 0.0, 0.0])
    a = np.full((12, 2), [0.05, -0.3]).astype(np.float32)  # the env takes the float32 values exactly
    env = gym.make(PUSHT_ENV_ID)
    _, info = env.reset(seed=5, options={"state": s})
    states = [info["state"]]
    for t in range(12):
        _, _, _, _, info = env.step(a[t].astype(np.float32))
        states.append(info["state"])
    np.testing.assert_array_equal(np.stack(states), P.rollout_batch(s[None], a[None])[0])


def test_check_env_passes():
    """check_env on the registered env. Allowed warnings: infinite action and proprio bounds (the
    original's actions are never clipped, so the agent can leave the world)."""
    allowed = ("action space minimum value is -infinity", "action space maximum value is infinity",
               "symmetric and normalized", "observation space minimum value is -infinity",
               "observation space maximum value is infinity")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(gym.make(PUSHT_ENV_ID, img_size=32).unwrapped)
    unexpected = [str(w.message) for w in caught if not any(x in str(w.message) for x in allowed)]
    assert unexpected == []


@pytest.mark.parametrize(
    "bad, match",
    [
        ([1.0, 2.0, 3.0], "7 numbers"),
        ([100, 100, 300, 300, np.nan, 0, 0], "finite"),
        ([100, 100, 3.0, 300, 0, 0, 0], "outside the walls"),
        ([100, 100, 300, 600, 0, 0, 0], "outside the walls"),
        ([-10, 100, 300, 300, 0, 0, 0], "outside the 512"),
        ("abc", "7 numbers"),
    ],
)
def test_bad_states_are_one_clear_error(bad, match):
    with pytest.raises(InputError, match=match):
        P.apply_states(bad)
    with pytest.raises(InputError):
        P.PushTEnv().reset(options={"state": bad})


def test_bad_actions_are_one_clear_error():
    w = P.PushTWorlds(REST[None])
    for bad in ([[np.inf, 0.0]], [[0.0, 0.0, 0.0]], [0.0, 0.0, 0.0, 0.0]):
        with pytest.raises(InputError):
            w.step(bad)
    with pytest.raises(InputError, match="shape"):
        P.rollout_batch(REST[None], np.zeros((2, 3, 2)))
    with pytest.raises(InputError, match="unknown reset options"):
        P.PushTEnv().reset(options={"start": REST})


def test_render_windows_match_a_whole_canvas_draw():
    """render_batch recomputes only a window around agent and block; drawing the whole canvas agrees."""
    states = np.array([[60.0, 470.0, 400.0, 120.0, 0.3, 0.0, 0.0], [256.0, 256.0, 30.0, 480.0, 4.0, 0.0, 0.0]])
    size = 48
    k = P._samples(size)
    c = (np.arange(size * k) + 0.5) * (512 / (size * k))
    xs, ys = c[None, :], c[:, None]
    for st, img in zip(states, P.render_batch(states, size)):
        layer = P._grid(size)[2].copy()
        d2 = (xs - st[0]) ** 2 + (ys - st[1]) ** 2
        layer[d2 <= 15**2] = 3
        layer[d2 <= 11**2] = 4
        bar, bar_edge, stem, stem_edge = P._t_masks(xs, ys, st[2], st[3], st[4])
        for mask, v in ((bar, 5), (bar_edge, 6), (stem, 5), (stem_edge, 6)):
            layer[mask] = v
        want = np.rint(P._PALETTE[layer].reshape(size, k, size, k, 3).mean(axis=(1, 3))).astype(np.uint8)
        np.testing.assert_array_equal(img, want)


def test_pusht_core_imports_stay_lean():
    code = (
        "import sys, mbq.env.pusht, mbq.env.pusht_data, mbq.env.base; "
        "bad = [m for m in ('typer', 'rich', 'matplotlib', 'sqlmodel', 'mbq.db', 'torch') if m in sys.modules]; "
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == ""
