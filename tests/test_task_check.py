"""One conformance suite for every world (mbq.env.check.check_task), and worlds from other packages
through the `mbq.tasks` entry-point group: the point mass, declared by a real (test) distribution's
entry point, plans, calibrates (GPTQ) and measures sensitivity through its Task alone."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest

from mbq.env import base
from mbq.env.check import TaskCheckError, check_task


@pytest.fixture()
def pointmass_package(tmp_path, monkeypatch):
    """A distribution on sys.path whose metadata declares the point mass in the mbq.tasks group."""
    dist = tmp_path / "site" / "mbq_pointmass-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: mbq-pointmass\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[mbq.tasks]\npointmass = helpers.pointmass_task:PointMassTask\n")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    base.reload_entry_points()
    yield
    base._REGISTRY.pop("pointmass", None)
    base._INSTANCES.pop("pointmass", None)
    monkeypatch.undo()
    base.reload_entry_points()


def test_every_registered_world_passes_the_conformance_suite(pointmass_package):
    assert {"wall", "pusht", "pointmass"} <= set(base.task_names())
    for name in base.task_names():
        check_task(base.get_task(name))


def test_a_world_that_breaks_the_protocol_is_told_what_it_breaks(pointmass_package):
    from helpers.pointmass_task import PointMassTask

    class Leaky(PointMassTask):
        def simulate(self, starts, params=None):
            sim = super().simulate(starts, params)
            step = sim.step
            sim.step = lambda actions, mask=None: step(actions, None)  # ignores the mask
            return sim

        def render_batch(self, states, img_size, params=None):
            return super().render_batch(states, img_size, params).astype(np.float32)

    with pytest.raises(TaskCheckError) as e:
        check_task(Leaky())
    msg = str(e.value)
    assert "unmasked episodes" in msg and "uint8" in msg


def test_a_world_from_an_entry_point_plans_calibrates_and_measures_sensitivity(pointmass_package, tmp_path):
    import torch

    from mbq.db import open_registry
    from mbq.execute import plan_cells
    from mbq.model import build_model, save_checkpoint
    from mbq.model.config import get_preset
    from mbq.plan import Budget
    from mbq.quant import apply_variant, resolve_variant
    from mbq.quant.calib import CalibRecipe, collect
    from mbq.quant.sensitivity import SensitivitySettings, measure_sensitivity

    task = base.get_task("pointmass")
    model = build_model(dataclasses.replace(get_preset("tiny"), name="tiny-pointmass", task="pointmass"), seed=2)
    data = collect(model, CalibRecipe(episodes=2, seed=1))
    start, goal = task.sample_start_goal(np.random.default_rng(1), None)
    assert torch.equal(data.images[:2], torch.from_numpy(task.render_batch(np.stack([start, goal]), model.img_size)))
    q = apply_variant(model, resolve_variant("uniform_int4_gptq", model))
    assert any(not torch.equal(a, b) for a, b in zip(q.state_dict().values(), model.state_dict().values()))
    sens = measure_sensitivity(model, SensitivitySettings(bits=(4,), problems=2, samples=8, calib_episodes=1, units="block"))
    assert sens.rows and all(np.isfinite(r.planning) for r in sens.rows)
    path = save_checkpoint(model, tmp_path / "pm")
    budget = Budget("pm", goal_H=2, opt_steps=1, max_iter=1, samples=8, topk=2, frameskip=model.frameskip)
    with open_registry(tmp_path / "mbq.db") as reg:
        from mbq.execute import prepare_plan

        prepare_plan(reg, model_ref=str(path), variants=["fp32"], budget=budget, seeds=[1], n_episodes=2,
                     goal_set="pm-goals", env="pointmass", device="cpu")
        out = plan_cells(reg, model_ref=str(path), variants=["fp32", "uniform_int4_gptq"], budget=budget, seeds=[1],
                         n_episodes=2, goal_set="pm-goals", device="cpu")
    assert out.planned == 4
    assert "helpers.pointmass_task" in sys.modules
