"""The PushT world model (issue 21): the pusht-tiny preset trains on PushT data in seconds, is
deterministic, round-trips through a checkpoint, plans PushT episodes; the shipped `pusht` model
loads by name and matches its pinned weight hash."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mbq.cli import app
from mbq.errors import InputError, UnknownNameError
from mbq.model import (
    PRESETS, SHIPPED_MODELS, ModelConfig, load_checkpoint, load_model, param_counts, read_metadata,
    save_checkpoint, shipped_model_path, weight_hash,
)
from mbq.model.train import TRAIN_PRESETS, PushTDataSpec, Trajectories, train_world_model, training_trajectories

pytestmark = pytest.mark.slow

# The weights `mbq train --preset pusht-small --seed 0 --out mbq/assets/pusht --threads 2` made
# (issue 21). Changing the shipped PushT model means changing this line.
PUSHT_WEIGHT_HASH = "28518dd037b1"


@pytest.fixture(scope="module")
def tiny_pusht() -> Trajectories:
    return training_trajectories(TRAIN_PRESETS["pusht-tiny"].data, img_size=16)


@pytest.fixture(scope="module")
def tiny_result(tiny_pusht):
    return train_world_model("pusht-tiny", tiny_pusht, seed=0)


def test_pusht_data_gives_the_four_number_proprio(tiny_pusht):
    spec = TRAIN_PRESETS["pusht-tiny"].data
    assert isinstance(spec, PushTDataSpec)
    n, t = spec.episodes, spec.length
    assert tiny_pusht.images.shape == (n, t + 1, 16, 16, 3)
    assert tiny_pusht.proprio.shape == (n, t + 1, 4) and tiny_pusht.actions.shape == (n, t, 2)
    from mbq.env.pusht_data import generate_dataset

    ds = generate_dataset(episodes=n, length=t, seed=spec.seed, img_size=16, scripted_share=spec.scripted_share)
    # proprio = state[0, 1, 5, 6] (agent x, y, vx, vy), the data of `mbq data pusht`
    assert np.array_equal(tiny_pusht.proprio.numpy(), ds.states[..., [0, 1, 5, 6]])
    assert tiny_pusht.content_hash == ds.content_hash


def test_pusht_tiny_trains_end_to_end(tiny_result, tiny_pusht):
    r = tiny_result
    m, model = r.metrics, r.model
    assert model.config.task == "pusht" and model.config.proprio_dim == 4
    pred = m["predictor_loss_curve"]
    assert pred[-1] < 0.9 * pred[0]
    assert m["encoder_steps"] > 0 and m["encoder_block_share"] is not None
    assert m["train_config"]["enc_objective"] == "dino" and m["train_config"]["corpus"]["pusht"] > 0
    assert m["tune_predictor_steps"] > 0
    assert len(m["rollout"]["pos_err_px"]) == TRAIN_PRESETS["pusht-tiny"].eval_steps
    # statistics of the training split: 2 action and 4 proprio numbers
    norm = model.normalization
    assert len(norm.action_mean) == 2 and len(norm.proprio_mean) == 4
    assert abs(norm.proprio_mean[0] - float(tiny_pusht.proprio[..., 0].mean())) < 60.0
    assert not model.training


def test_pusht_training_is_deterministic_for_a_seed(tiny_pusht):
    tc = dataclasses.replace(TRAIN_PRESETS["pusht-tiny"], pred_epochs=1, tune_epochs=0)
    a = train_world_model("pusht-tiny", tiny_pusht, config=tc, seed=2)
    b = train_world_model("pusht-tiny", tiny_pusht, config=tc, seed=2)
    c = train_world_model("pusht-tiny", tiny_pusht, config=tc, seed=3)
    assert weight_hash(a.model.state_dict()) == weight_hash(b.model.state_dict())
    assert weight_hash(a.model.state_dict()) != weight_hash(c.model.state_dict())


def test_a_pusht_checkpoint_round_trips(tiny_result, tmp_path):
    folder = save_checkpoint(tiny_result.model, tmp_path / "ck", seed=0, dataset_hash=tiny_result.dataset_hash)
    back = load_checkpoint(folder)
    sa, sb = tiny_result.model.state_dict(), back.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert back.config == PRESETS["pusht-tiny"] and back.config.task == "pusht"
    assert back.normalization == tiny_result.model.normalization
    assert json.loads((folder / "model.json").read_text())["config"]["task"] == "pusht"
    z = back.encode(torch.zeros(3, 16, 16, 3, dtype=torch.uint8), torch.zeros(3, 4))
    out = back.rollout(z, torch.zeros(3, 2, 10))
    assert out.visual.shape[:2] == (3, 3) and out.proprio.shape == (3, 3, back.config.proprio_emb_dim)


def test_the_wall_configs_do_not_name_a_task():
    # the field is left out for the Wall, so stored Wall configurations read as before it existed
    for name in ("tiny", "wall-dino", "wall-small", "dinowm"):
        d = PRESETS[name].to_dict()
        assert "task" not in d and ModelConfig.from_dict(d).task == "wall"
    assert PRESETS["pusht-small"].to_dict()["task"] == "pusht"
    assert json.loads((shipped_model_path("default") / "model.json").read_text())["config"] == PRESETS["wall-dino"].to_dict()


def test_a_learned_pusht_model_plans_pusht_episodes(tiny_result):
    from mbq.env.pusht_data import draw_goal
    from mbq.plan import Budget, EpisodeSpec, episode_noise_seed, plan_episodes

    budget = Budget("t", goal_H=2, opt_steps=1, max_iter=1, samples=8, topk=2)
    specs = []
    for e in range(2):
        g = draw_goal(1, e)
        specs.append(EpisodeSpec.of_task("pusht", g["start"], g["goal"], episode_noise_seed("pusht", 1, e)))
    res = plan_episodes(tiny_result.model, specs, budget)
    assert len(res) == 2 and all(r.env_steps == 10 and r.mpc_iters == 1 for r in res)
    assert all(len(r.final_state_full) == 7 and np.isfinite(r.signals["div_visual_emb"]) for r in res)


def test_mbq_train_trains_the_pusht_preset_and_refuses_wall_data(tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["train", "--preset", "pusht-tiny", "--seed", "0", "--epochs", "1", "--out", str(tmp_path / "ck")])
    assert res.exit_code == 0, res.output
    m = load_model(tmp_path / "ck")
    assert m.config.name == "pusht-tiny" and read_metadata(tmp_path / "ck")["train_command"].startswith(
        "mbq train --preset pusht-tiny")
    from mbq.env.data import generate_dataset, save_dataset

    wall = tmp_path / "wall.safetensors"
    save_dataset(generate_dataset(episodes=4, length=6, seed=0, img_size=16), wall)
    bad = runner.invoke(app, ["train", "--preset", "pusht-tiny", "--data", str(wall), "--out", str(tmp_path / "x")])
    assert bad.exit_code == 1 and "error:" in bad.output and "PushT" in bad.output
    assert not (tmp_path / "x" / "model.safetensors").exists()


def test_mbq_train_of_the_pusht_path_gives_the_same_weights_in_fresh_processes(tmp_path):
    # the shipped model's command (torch's default there: 2 threads on 2 cores), on the tiny preset of the
    # same code path, twice in new interpreters
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    hashes = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        subprocess.run(
            [sys.executable, "-m", "mbq", "train", "--preset", "pusht-tiny", "--seed", "0", "--threads", "2",
             "--epochs", "1", "--out", str(out)], cwd=root, check=True, capture_output=True, text=True,
        )
        hashes.append(read_metadata(out)["weight_hash"])
    assert hashes[0] == hashes[1]


def test_wall_data_for_a_pusht_preset_is_one_clear_error():
    from mbq.env.data import generate_dataset

    with pytest.raises(InputError, match="PushT"):
        training_trajectories(TRAIN_PRESETS["pusht-tiny"].data, 16, base=generate_dataset(episodes=2, length=6, seed=0, img_size=16))
    wall = training_trajectories(TRAIN_PRESETS["tiny"].data, 16)
    with pytest.raises(InputError, match="proprio"):
        train_world_model("pusht-tiny", wall, seed=0)


def test_the_shipped_pusht_model_loads_by_name_and_matches_its_pinned_hash():
    assert "pusht" in SHIPPED_MODELS
    folder = shipped_model_path("pusht")
    assert (folder / "model.safetensors").stat().st_size < 5 * 2**20  # a few MB at most
    m = load_model("pusht")
    meta = read_metadata(folder)
    assert weight_hash(m.state_dict()) == meta["weight_hash"]
    assert meta["weight_hash"].startswith(PUSHT_WEIGHT_HASH)
    # the README's command (trained into a scratch folder and copied here: --out changes no weight)
    assert re.fullmatch(r"mbq train --preset pusht-small --seed 0 --out \S+( --threads 2)?", meta["train_command"])
    assert m.config == PRESETS["pusht-small"] and m.config.task == "pusht"
    # the shipped weights were made by today's recipe (a changed preset must ship a retrained model)
    assert meta["metrics"]["train_config"] == json.loads(json.dumps(TRAIN_PRESETS["pusht-small"].to_dict()))
    # encoder and predictor of comparable quantizable size, 12 encoder blocks for the retention ladder
    c = param_counts(m)
    assert 0.5 <= c["encoder"]["linear"] / c["predictor"]["linear"] <= 2.0
    from mbq.quant import resolve_variant

    rv = resolve_variant("ret25_tail", m)
    kept = {n for n, b in rv.bitmap.items() if n.startswith("encoder.") and b == 32}
    assert {n.split(".")[2] for n in kept} == {"9", "10", "11"}
    assert resolve_variant("e4p8", m).encoder_bits == 4 and resolve_variant("e4p8", m).predictor_bits == 8


def test_an_unknown_shipped_name_lists_the_shipped_models():
    with pytest.raises(UnknownNameError, match="pusht"):
        shipped_model_path("nope")


def test_the_planner_worlds_accept_states_the_dynamics_reached_outside_the_canvas():
    # the agent is never clipped and passes through the walls, so planning can move it off the
    # canvas; the oracle and the executing worlds start from such states, user input is still checked
    from mbq.env import get_task
    from mbq.env.pusht import PushTWorlds, check_states

    s = np.array([[-1.8, 185.5, 256.0, 256.0, 0.3, -40.0, 0.0]])
    with pytest.raises(InputError, match="outside"):
        check_states(s)
    with pytest.raises(InputError, match="outside"):
        PushTWorlds(s)
    sim = get_task("pusht").simulate(s)
    assert sim.states[0, 0] < 0 and np.isfinite(sim.step(np.zeros((1, 2)))).all()
    with pytest.raises(InputError, match="finite"):
        get_task("pusht").simulate(np.full((1, 7), np.nan))


def test_a_model_is_refused_on_another_worlds_episodes(tiny_result):
    from mbq.env.pusht_data import draw_goal
    from mbq.errors import ConfigError
    from mbq.model import build_model
    from mbq.plan import Budget, EpisodeSpec, plan_episodes

    budget = Budget("t", goal_H=1, opt_steps=1, max_iter=1, samples=4, topk=2)
    g = draw_goal(1, 0)
    pusht_ep = [EpisodeSpec.of_task("pusht", g["start"], g["goal"], 0)]
    with pytest.raises(ConfigError, match="made for the 'wall' world"):
        plan_episodes(build_model("tiny"), pusht_ep, budget)
    wall_ep = [EpisodeSpec.of_task("wall", np.array([10.0, 10.0]), np.array([50.0, 50.0]), 0)]
    with pytest.raises(ConfigError, match="made for the 'pusht' world"):
        plan_episodes(tiny_result.model, wall_ep, budget)
