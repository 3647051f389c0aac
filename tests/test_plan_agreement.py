"""Rank agreement of two world models over the planner's candidates (mbq.plan.agreement)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mbq.env import rollout_batch
from mbq.errors import InputError
from mbq.model import build_model
from mbq.plan.agreement import candidate_costs, rank_agreement
from mbq.plan.oracle import TrueDynamicsModel

REF = build_model("tiny", seed=0)
A = REF.frameskip * REF.action_dim


def _latent(oracle, xy):
    return oracle._latent(torch.from_numpy(np.asarray(xy, dtype=np.float64))[:, None])


def _candidates(e, s, h=3, seed=0):
    return torch.randn(e, s, h, A, generator=torch.Generator().manual_seed(seed))


def test_a_model_agrees_with_itself_and_its_costs_are_the_planners_objective():
    m = TrueDynamicsModel(REF)
    starts, goals = np.array([[10.0, 20.0], [20.0, 40.0]]), np.array([[20.0, 25.0], [8.0, 30.0]])
    cand = _candidates(2, 40)
    visual, cost = candidate_costs(m, _latent(m, starts), _latent(m, goals), cand)
    assert not visual.any()  # this model's latent has no visual part
    ag = rank_agreement(cost, cost.copy(), 5)
    np.testing.assert_array_equal(ag.rho, [1.0, 1.0])
    np.testing.assert_array_equal(ag.topk_overlap, [1.0, 1.0])
    np.testing.assert_array_equal(ag.model_topk, ag.ref_topk)
    # the cost is the last frame's mean squared distance to the goal (no visual part in this model)
    raw = REF.denormalize_actions(cand.reshape(80, 3, A)).double().numpy()
    final = rollout_batch(np.repeat(starts, 40, axis=0), raw)[:, -1].reshape(2, 40, 2)
    np.testing.assert_allclose(ag.model_cost, ((final - goals[:, None]) ** 2).mean(-1), rtol=1e-5)
    assert np.all(np.diff(np.take_along_axis(ag.model_cost, ag.model_topk, axis=1), axis=1) >= 0)


def test_goals_on_opposite_sides_give_reversed_rankings():
    # start in the left room; the model's goal lies left of it, the reference's right of it
    m = TrueDynamicsModel(REF)
    start, cand = _latent(m, [[16.0, 30.0]]), _candidates(1, 200)
    left = candidate_costs(m, start, _latent(m, [[4.0, 30.0]]), cand)[1]
    ag = rank_agreement(left, candidate_costs(m, start, _latent(m, [[28.0, 30.0]]), cand)[1], 20)
    assert ag.rho[0] < -0.5 and ag.topk_overlap[0] <= 0.1
    # a constant row has no ranking: nan, not a number that looks like agreement
    assert np.isnan(rank_agreement(np.ones((1, 5)), np.arange(5.0)[None], 2).rho[0])


def test_bad_shapes_are_one_clear_error():
    m = TrueDynamicsModel(REF)
    z = _latent(m, [[16.0, 30.0]])
    with pytest.raises(InputError, match="topk"):
        rank_agreement(np.zeros((1, 10)), np.zeros((1, 10)), 11)
    with pytest.raises(InputError, match="one shape"):
        rank_agreement(np.zeros((1, 10)), np.zeros((2, 10)), 3)
    with pytest.raises(InputError, match="episodes"):
        candidate_costs(m, z, z, _candidates(2, 10))
    with pytest.raises(InputError, match="candidates"):
        candidate_costs(m, z, z, _candidates(1, 10)[0])


def test_the_pusht_queries_benchmark_runs_on_the_shipped_model(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "pusht_queries.py"
    out = tmp_path / "q.json"
    args = [sys.executable, str(script), "pusht", "--episodes", "2", "--samples", "12", "--topk", "3", "--threads", "1"]
    r = subprocess.run([*args, "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())["models"]["pusht"]
    for name in ("cem0", "near"):
        m = res[name]
        assert all(-1.0 <= m[k] <= 1.0 for k in ("rho", "rho_visual", "rho_proprio", "rho_visual_block", "rho_true_visual_block"))
        assert -1.0 <= m["rho"] <= 1.0 and 0.0 <= m["topk_overlap"] <= 1.0 and 0.0 <= m["success_all"] <= 1.0
    assert "near" in r.stdout and "rho" in r.stdout
    for extra in (["--json", "/proc/q.json"], ["--steps", "6"]):
        bad = subprocess.run([*args, *extra], capture_output=True, text=True, timeout=300)
        assert bad.returncode == 1 and bad.stderr.strip().startswith("error:") and len(bad.stderr.strip().splitlines()) == 1
