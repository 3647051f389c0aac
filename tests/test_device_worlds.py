"""DINO-WM's worlds come with its checkpoints (issue 32): an imported PushT run is a PushT model that
plans PushT goals, and its calibration and sensitivity problems are drawn in PushT; a run of a world
mbq does not have is refused in one line."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mbq.errors import InputError
from mbq.ingest import dinowm as ing

from helpers.dinowm_testdata import Tiny, hydra_text, make_run

PUSHT = Tiny(num_hist=1, env_name="pusht", proprio_dim=4, frameskip=5, img_size=64)


@pytest.fixture(scope="module")
def pusht_model(tmp_path_factory):
    root = tmp_path_factory.mktemp("pusht-run")
    run = make_run(root, PUSHT, seed=3, with_decoder=False,
                   hydra_override=hydra_text(PUSHT).replace("has_decoder: true", "has_decoder: false"))
    res = ing.import_dinowm(run.run_dir, run.dinov2, root / "model", stats=run.stats, stats_source="test", device="cpu")
    return res


def test_an_imported_pusht_run_is_a_pusht_model_that_plans_pusht_goals(pusht_model, tmp_path):
    from mbq.db import open_registry
    from mbq.execute import plan_cells
    from mbq.plan import Budget

    assert pusht_model.config.task == "pusht"
    budget = Budget("ptiny", goal_H=2, opt_steps=1, max_iter=1, samples=8, topk=2, frameskip=5)
    with open_registry(tmp_path / "mbq.db") as reg:
        reg.upsert_model("pt", pusht_model.weight_hash, path=str(pusht_model.folder), config=pusht_model.config.to_dict())
        from mbq.execute import prepare_plan

        prepare_plan(reg, model_ref="pt", variants=["fp32"], budget=budget, seeds=[1], n_episodes=2,
                     goal_set="pusht-goals", env="pusht", device="cpu")
        out = plan_cells(reg, model_ref="pt", variants=["fp32", "uniform_int8"], budget=budget, seeds=[1],
                         n_episodes=2, goal_set="pusht-goals", device="cpu")
        eps = [e for s in reg.run_summaries() for e, _ in reg.episode_rows(s.run.id)]
    assert out.planned == 4 and {e.task for e in eps} == {"pusht"}
    assert all(len(e.final_state) == 7 for e in eps)  # PushT's whole state: agent, block, angle, velocity


def test_calibration_and_sensitivity_of_a_pusht_model_use_pusht_frames(pusht_model):
    from mbq.env import get_task
    from mbq.model import load_model
    from mbq.quant.calib import CalibRecipe, collect
    from mbq.quant.sensitivity import SensitivitySettings, _problems

    model = load_model(pusht_model.folder)
    data = collect(model, CalibRecipe(episodes=2, seed=5))
    pusht = get_task("pusht")
    start, goal = pusht.sample_start_goal(np.random.default_rng(5), None)
    want = torch.from_numpy(pusht.render_batch(np.stack([start, goal]), model.img_size, None))
    assert torch.equal(data.images[:2], want)  # the first problem's start and goal, as PushT draws them
    assert data.proprio.shape[1] == len(pusht.proprio_index) == 4
    wall = torch.from_numpy(get_task("wall").render_batch(np.array([[32.0, 32.0]]), model.img_size, None))
    assert not torch.equal(data.images[:1], wall)
    s_img, s_prop, *_ = _problems(model, SensitivitySettings(problems=2))
    start2, _ = pusht.sample_start_goal(np.random.default_rng(0), None)
    assert torch.equal(s_img[:1], torch.from_numpy(pusht.render_batch(start2[None], model.img_size, None)))
    assert s_prop.shape == (2, 4)


def test_a_run_of_another_world_is_refused_in_one_line(tmp_path):
    s = Tiny(num_hist=1)
    text = hydra_text(s).replace("has_decoder: true", "has_decoder: false").replace("name: wall", "name: point_maze")
    run = make_run(tmp_path, s, seed=4, with_decoder=False, hydra_override=text)
    with pytest.raises(InputError, match="point_maze") as e:
        ing.import_dinowm(run.run_dir, run.dinov2, tmp_path / "m", stats=run.stats)
    assert "\n" not in str(e.value) and not (tmp_path / "m").exists()
