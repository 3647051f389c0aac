"""An episode's outcome is bit-identical whatever its batch, its position in it, or the process."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from mbq.env import sample_start_goal
from mbq.plan import Budget, EpisodeSpec, episode_noise_seed, plan_episodes
from helpers.plan_toy import LinearToyModel


def _specs(n, goal_set="wall", seed=1):
    out = []
    for e in range(n):
        start, goal = sample_start_goal(np.random.default_rng([seed, e]), None)
        out.append(EpisodeSpec.wall(start, goal, 32, 30, episode_noise_seed(goal_set, seed, e)))
    return out


def _key(r):
    """Everything but the wall time, with NaN made comparable; floats compared exactly."""
    d = dataclasses.asdict(r)
    d.pop("wall_time_s")
    d["signals"] = {k: (None if math.isnan(v) else v.hex()) for k, v in d["signals"].items()}
    for k in ("final_dist", "init_dist", "div_visual_sq", "div_proprio_sq"):
        d[k] = d[k].hex()
    d["final_state"] = [x.hex() for x in d["final_state"]]
    return d


def _check_compositions(model, specs, budget):
    full = [_key(r) for r in plan_episodes(model, specs, budget)]
    n = len(specs)
    rev = [_key(r) for r in plan_episodes(model, specs[::-1], budget)][::-1]
    assert rev == full
    odd = list(range(1, n, 2))
    sub = [_key(r) for r in plan_episodes(model, [specs[i] for i in odd], budget)]
    assert sub == [full[i] for i in odd]
    one = [_key(plan_episodes(model, [specs[i]], budget)[0]) for i in (0, n - 1)]
    assert one == [full[0], full[n - 1]]
    # a batch with other episodes mixed in (a different goal set's episodes around it)
    others = _specs(3, goal_set="other", seed=7)
    mixed = [_key(r) for r in plan_episodes(model, [others[0], specs[2], others[1], others[2], specs[0]], budget)]
    assert [mixed[1], mixed[4]] == [full[2], full[0]]
    return full


@pytest.mark.parametrize("rules", [("iteration_end", "none"), ("iteration_end", "episode"), ("any_step", "episode")])
def test_toy_model_is_invariant_to_batch_composition(rules):
    b = Budget("t", goal_H=3, opt_steps=3, max_iter=2, samples=40, topk=6, success_at=rules[0], oracle_stop=rules[1])
    full = _check_compositions(LinearToyModel(), _specs(5), b)
    # episodes differ from one another (the check is not vacuous)
    assert len({json.dumps(k, sort_keys=True) for k in full}) == 5


def test_tiny_world_model_is_invariant_to_batch_composition():
    from mbq.model import build_model

    model = build_model("tiny", seed=3)
    b = Budget("t", goal_H=2, opt_steps=2, max_iter=2, samples=24, topk=4, oracle_stop="episode")
    _check_compositions(model, _specs(5), b)


def test_batch_oracle_outcome_depends_on_its_batch_only():
    """oracle_stop = "batch": an episode's outcome is a function of its batch (label), nothing else."""
    b = Budget("t", goal_H=3, opt_steps=3, max_iter=2, samples=40, topk=6, oracle_stop="batch")
    model = LinearToyModel()
    run, others = _specs(4), _specs(3, goal_set="other", seed=7)
    alone = [_key(r) for r in plan_episodes(model, run, b)]
    # the same batch planned in one call with another batch, in another order
    mixed = plan_episodes(model, [others[0], run[3], run[1], others[1], run[0], others[2], run[2]], b,
                          batches=["o", "r", "r", "o", "r", "o", "r"])
    assert [_key(mixed[i]) for i in (4, 2, 6, 1)] == alone
    assert [_key(r) for r in plan_episodes(model, run[::-1], b)][::-1] == alone


def test_outcome_is_identical_in_another_process():
    b = Budget("t", goal_H=2, opt_steps=2, max_iter=2, samples=24, topk=4)
    here = [_key(r) for r in plan_episodes(LinearToyModel(), _specs(3), b)]
    code = f"""
import json, sys
sys.path.insert(0, {str(__import__('pathlib').Path(__file__).parent)!r})
import torch; torch.set_num_threads(1)
from test_plan_determinism import _key, _specs
from helpers.plan_toy import LinearToyModel
from mbq.plan import Budget, plan_episodes
b = Budget("t", goal_H=2, opt_steps=2, max_iter=2, samples=24, topk=4)
print(json.dumps([_key(r) for r in plan_episodes(LinearToyModel(), _specs(3)[::-1], b)][::-1]))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert json.loads(out.strip().splitlines()[-1]) == json.loads(json.dumps(here))


def test_different_noise_seeds_give_different_plans():
    b = Budget("t", goal_H=3, opt_steps=2, max_iter=1, samples=16, topk=4, oracle_stop="none")
    s = _specs(1)[0]
    other = EpisodeSpec("wall", s.start, s.goal, s.params, s.noise_seed + 1)
    a, c = plan_episodes(LinearToyModel(), [s, other], b)
    assert a.final_state != c.final_state


def test_benchmark_helper_compares_batched_and_looped_outcomes():
    from mbq.plan.bench import bench_planner, bench_specs

    b = Budget("t", goal_H=2, opt_steps=2, max_iter=1, samples=16, topk=4)
    r = bench_planner(LinearToyModel(), b, bench_specs(3))
    assert r.identical is True and r.episodes == 3 and r.loop_s > 0 and r.speedup > 0
    assert set(r.to_dict()) >= {"episodes_per_min", "speedup", "batched_s", "loop_s", "identical"}
