"""The Wall environment against the rules of dino-wm.md section 1, case by case.

Default layout W = 32, D = 30: wall faces x = 29 and x = 35, door rows 26 .. 34, borders 4 and 60.
Every expected position below is worked out by hand from the rules (comments show the arithmetic).
"""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from mbq.env import (
    DEFAULT_LAYOUT,
    ENV_ID,
    Layout,
    WallEnv,
    check_states,
    render_batch,
    rollout_batch,
    sample_layout,
    sample_start_goal,
    step_batch,
)
from mbq.errors import InputError


def step(p, a, layout=DEFAULT_LAYOUT):
    return step_batch(np.array([p], float), np.array([a], float), layout.wall_x, layout.door_y)[0]


GOLDEN = [
    # door edge from above: (31,32) -> (32,36) crosses y = 34 at t = 0.5, x = 31.5 in [29, 35]
    # -> (31.5 + 0.5, 34 - 0.5), returned at once
    ("door edge, moving down", (31, 32), (0.5, 2), (32.0, 33.5)),
    # door edge from below: (33,28) -> (31,24) crosses y = 26 at t = 0.5, x = 32 -> (32.5, 26.5)
    ("door edge, moving up", (33, 28), (-1, -2), (32.5, 26.5)),
    # wall face from the left room: (25,10) -> (31,12) crosses x = 29 at t = 2/3, y = 11.333 (no hole)
    # -> (29 - 0.5, 11.333 + 0.5)
    ("wall face from the left", (25, 10), (3, 1), (28.5, 10 + 4 / 3 + 0.5)),
    # wall face from the right room: W = 32 <= 40, so the left line is x = 35 with the hole;
    # (40,50) -> (34,50) crosses at y = 50 -> (35 + 0.5, 50 + 0.5)
    ("wall face from the right", (40, 50), (-3, 0), (35.5, 50.5)),
    # bottom border: (10,58) -> (12,62) crosses y = 60 at x = 11 -> (11 + 0.5, 60 - 0.5)
    ("bottom border", (10, 58), (1, 2), (11.5, 59.5)),
    # left border: (6,20) -> (2,22) crosses x = 4 at y = 21 -> (4 + 0.5, 21 + 0.5)
    ("left border", (6, 20), (-2, 1), (4.5, 21.5)),
    # corner, a tie: both lines are met at (4,4), equally near; the vertical hit wins only when strictly
    # nearer, so the horizontal push-back (4 + 0.5, 4 + 0.5) applies
    ("corner, tie", (5, 5), (-1, -1), (4.5, 4.5)),
    # corner, vertical nearer: (6,5) -> (2,4): x = 4 at (4, 4.5) (distance^2 4.25), y = 4 at (2, 4)
    # (distance^2 16) -> vertical push-back (4.5, 5.0)
    ("corner, vertical nearer", (6, 5), (-2, -0.5), (4.5, 5.0)),
    # push-back onto a bound: (5,59.7) -> (3,59.7) hits x = 4 at y = 59.7 -> (4.5, 60.2), clamped to 60,
    # which lies on the bound and moves 0.3 inside -> (4.5, 59.7)
    ("clamp and inset", (5, 59.7), (-1, 0), (4.5, 59.7)),
    # vertical move into the top border near the wall: x stays 28.8 (dx = 0), hit (28.8, 4) ->
    # (29.3, 4.5); x is clamped to the room's right line 29 and moved 0.3 inside -> (28.7, 4.5)
    ("vertical move, clamp into the room", (28.8, 6), (0, -1.5), (28.7, 4.5)),
    # through the door: (26,29) -> (38,30) crosses x = 29 at y = 29.25, inside [26, 34] -> no hit
    ("through the door", (26, 29), (6, 0.5), (38.0, 30.0)),
    # vertical moves (dx = 0): free, into the bottom border, across a door edge
    ("vertical move, free", (20, 30), (0, -3), (20.0, 24.0)),
    ("vertical move, border", (20, 58), (0, 2), (20.5, 59.5)),  # hit (20, 60) -> (20.5, 59.5)
    ("vertical move, door edge", (31, 30), (0, 3), (31.5, 33.5)),  # crosses y = 34 at x = 31
    # a dot on the wall-face line inside the door band moving straight down: door edge at x = 29
    ("vertical move on the face line", (29, 30), (0, 3), (29.5, 33.5)),
    # no move at all
    ("zero action", (20, 30), (0, 0), (20.0, 30.0)),
]


@pytest.mark.parametrize("name,p,a,expected", GOLDEN, ids=[g[0] for g in GOLDEN])
def test_golden_collisions(name, p, a, expected):
    np.testing.assert_allclose(step(p, a), expected, rtol=0, atol=1e-12)


def test_door_edge_touching_counts():
    """A deliberate difference: landing exactly on a door edge and moving on is stopped.

    (27,25) -> (29,25.5) touches x = 29 at y = 25.5 (outside the band) -> pushed to (28.5, 26.0);
    then -> (30.5, 26) crosses x = 29 at y = 26 (in the band) -> no hit; then straight up: the move
    starts on y = 26 inside the wall columns. The original's strict test would let it go to (30.5, 22),
    inside the wall; here it stops at (30.5 + 0.5, 26 + 0.5).
    """
    traj = rollout_batch([[27, 25]], [[[1, 0.25], [1, 0], [0, -2]]])[0]
    np.testing.assert_allclose(traj[1:], [[28.5, 26.0], [30.5, 26.0], [31.0, 26.5]], atol=1e-12)


def test_original_quirks_for_long_moves_are_kept():
    """The original tests a dot in the door passage only against the line behind it.

    A 40 px move right from the passage is not stopped by the right border (lines x = 4 and x = 29 are
    the only vertical ones tested) ...
    """
    np.testing.assert_allclose(step((31, 30), (20, 0)), (71.0, 30.0))
    # ... and with a door near the top border (D = 10, rows 6..14) a border hit after leaving the passage
    # is clamped into the room the dot started in: (31.99, 9) -> (37.99, 4) crosses y = 6 at x = 35.59
    # (outside the wall columns), touches y = 4 at x = 37.99 -> (38.49, 4.5) -> x clamped to [4, 29]
    # -> 28.7. The move is 7.8 px long; the property tests stay below 6.4 px.
    np.testing.assert_allclose(step((31.99, 9), (3, -2.5), Layout(32, 10)), (28.7, 4.5), atol=1e-12)
    # ... and the door edges come first: (28.9,20) -> (29.5,36) meets the wall face x = 29 at y = 22.7
    # (outside the door), but it also crosses y = 34 at x = 29.425, and that rule returns at once
    np.testing.assert_allclose(step((28.9, 20), (0.3, 8)), (29.925, 33.5), atol=1e-12)


def test_batch_takes_one_layout_per_state():
    # (20,10) -> (30,10): through the door when D = 10 (rows 6..14), a wall hit at x = 29 when D = 30
    p = np.array([[20.0, 10.0], [20.0, 10.0]])
    a = np.array([[5.0, 0.0], [5.0, 0.0]])
    out = step_batch(p, a, np.array([32, 32]), np.array([10, 30]))
    np.testing.assert_allclose(out, [[30.0, 10.0], [28.5, 10.5]])


def test_step_batch_keeps_leading_shape_and_accepts_lists():
    s = np.full((3, 4, 2), 20.0)
    assert step_batch(s, np.zeros((3, 4, 2))).shape == (3, 4, 2)
    assert step_batch([20, 30], [1, 0]).tolist() == [22.0, 30.0]


@pytest.mark.parametrize(
    "states,actions,msg",
    [
        ([[np.nan, 30]], [[0, 0]], "finite"),
        ([[20, 30]], [[np.inf, 0]], "finite"),
        ([[20, 30]], [[1e308, 0]], "too large"),
        ([[20, 30]], [[0, 0], [0, 0]], "same shape"),
        ([[20, 30, 1]], [[0, 0, 0]], r"\(\.\.\., 2\)"),
    ],
)
def test_step_batch_bad_input(states, actions, msg):
    with pytest.raises(InputError, match=msg):
        step_batch(states, actions)


@pytest.mark.parametrize("w,d,msg", [(13, 30, "wall_x"), (51, 30, "wall_x"), (32, 8, "door_y"), (32.5, 30, "integer")])
def test_bad_layouts(w, d, msg):
    with pytest.raises(InputError, match=msg):
        Layout(w, d)
    with pytest.raises(InputError):
        step_batch([[20, 30]], [[0, 0]], w, d)


def test_layout_parse():
    assert Layout.parse("20,40") == Layout(20, 40)
    assert Layout.parse((20, 40)) == Layout.parse({"W": 20, "D": 40}) == Layout.parse({"wall_x": 20, "door_y": 40})
    assert Layout.parse(None) == DEFAULT_LAYOUT == Layout(32, 30)
    assert Layout(32, 30).as_dict() == {"W": 32, "D": 30}
    for bad in ("32", "a,b", {"x": 1}, 5):
        with pytest.raises(InputError):
            Layout.parse(bad)


@pytest.mark.parametrize(
    "state,msg",
    [((2, 30), "outside the arena"), ((60, 30), "outside the arena"), ((20, 70), "outside"),
     ((30, 10), "inside the wall"), ((35, 50), "inside the wall"), ((np.nan, 3), "finite")],
)
def test_check_states_rejects(state, msg):
    with pytest.raises(InputError, match=msg):
        check_states(state)


def test_check_states_accepts_rooms_and_door():
    check_states([[10, 10], [32, 30], [50, 55], [29, 26]])


def test_sampler_ranges_and_swap():
    rng = np.random.default_rng(0)
    pairs = np.array([np.concatenate(sample_start_goal(rng)) for _ in range(4000)])  # sx sy gx gy
    xs = pairs[:, [0, 2]]
    left, right = np.min(xs, axis=1), np.max(xs, axis=1)
    assert left.min() >= 7.4 and left.max() <= 25.6
    assert right.min() >= 38.4 and right.max() <= 56.6
    assert pairs[:, [1, 3]].min() >= 7.4 and pairs[:, [1, 3]].max() <= 56.6
    swapped = np.mean(pairs[:, 0] > 32)
    assert 0.45 < swapped < 0.55  # the 50 % swap: start in the right room about half the time


def test_sampler_is_deterministic_and_follows_layout():
    a = sample_start_goal(np.random.default_rng([3, 7]), Layout(20, 12))
    b = sample_start_goal(np.random.default_rng([3, 7]), (20, 12))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    rng = np.random.default_rng(1)
    for _ in range(200):
        lay = sample_layout(rng)
        assert 20 <= lay.wall_x < 45 and 10 <= lay.door_y < 55
        s, g = sample_start_goal(rng, lay)
        check_states([s, g], lay)
        assert (s[0] < lay.wall_x_min) != (g[0] < lay.wall_x_min)  # opposite rooms
        for p in (s, g):
            assert p[0] <= lay.wall_x_min - 3.4 or p[0] >= lay.wall_x_max + 3.4


def test_check_env_passes():
    """check_env on the registered env; the warnings left are allowed for these reasons:

    - infinite action bounds and "use a symmetric normalised Box": the original's actions are unbounded
      (the planner's CEM samples are too); clipping or rescaling would change the dynamics;
    - infinite proprio bounds: a long move out of the door passage can leave the canvas (an original
      quirk kept on purpose, see mbq/env/wall.py), so no finite box is honest.
    """
    allowed = ("action space minimum value is -infinity", "action space maximum value is infinity",
               "symmetric and normalized", "observation space minimum value is -infinity",
               "observation space maximum value is infinity")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(gym.make(ENV_ID).unwrapped)
    unexpected = [str(w.message) for w in caught if not any(a in str(w.message) for a in allowed)]
    assert unexpected == []


def test_reset_with_explicit_start_goal_layout():
    env = gym.make(ENV_ID, img_size=65)
    obs, info = env.reset(seed=0, options={"start": (10, 30), "goal": (13, 30), "layout": (40, 20)})
    assert obs["visual"].shape == (65, 65, 3) and obs["visual"].dtype == np.uint8
    assert obs["proprio"].dtype == np.float32 and obs["proprio"].tolist() == [10.0, 30.0]
    assert info["distance"] == pytest.approx(3.0) and info["success"]
    assert info["layout"] == Layout(40, 20)
    obs, reward, terminated, truncated, info = env.step(np.array([-1.0, 0.0], np.float32))
    assert info["state"].tolist() == [8.0, 30.0] and info["distance"] == pytest.approx(5.0)
    assert not terminated and reward == 0.0 and not truncated
    obs, reward, terminated, _, info = env.step(np.array([1.5, 0.0]))
    assert terminated and reward == 1.0 and info["distance"] == pytest.approx(2.0)


@pytest.mark.parametrize(
    "options,msg",
    [({"start": (30, 10)}, "inside the wall"), ({"goal": (100, 10)}, "outside"), ({"start": (1, 2, 3)}, "two numbers"),
     ({"layout": (5, 5)}, "wall_x"), ({"speed": 1}, "unknown reset options")],
)
def test_reset_rejects_bad_options(options, msg):
    with pytest.raises(InputError, match=msg):
        WallEnv().reset(seed=0, options=options)


def test_same_seed_same_actions_same_trajectory():
    def run(seed):
        env = gym.make(ENV_ID, random_layout=True)
        obs, info = env.reset(seed=seed)
        rng = np.random.default_rng(5)
        out = [info["state"]]
        for _ in range(30):
            obs, *_, info = env.step(rng.normal(size=2).astype(np.float32))
            out.append(info["state"])
        return np.array(out), obs["visual"], info["layout"]

    a, b, c = run(11), run(11), run(12)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[2] == b[2]
    assert not np.array_equal(a[0], c[0])


def test_env_step_agrees_with_step_batch():
    env = WallEnv()
    _, info = env.reset(seed=3)
    rng = np.random.default_rng(0)
    acts = rng.normal(scale=1.5, size=(40, 2))
    traj = rollout_batch(info["state"][None], acts[None])[0]
    for t, a in enumerate(acts):
        *_, info = env.step(a)
        np.testing.assert_array_equal(info["state"], traj[t + 1])


def test_render_mode_returns_the_observation():
    env = gym.make(ENV_ID, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(env.render(), obs["visual"])
    np.testing.assert_array_equal(obs["visual"], render_batch(obs["proprio"][None].astype(float))[0])


def test_core_imports_stay_lean():
    code = (
        "import sys, mbq.env, mbq.env.data; "
        "bad = [m for m in ('typer', 'rich', 'matplotlib', 'sqlmodel', 'mbq.db', 'torch') if m in sys.modules]; "
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == ""
