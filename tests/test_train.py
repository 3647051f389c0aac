"""Training: the tiny preset trains end to end, its losses go down, it is deterministic; the CLI."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from typer.testing import CliRunner

from mbq.cli import app
from mbq.errors import InputError
from mbq.model import build_model, load_model
from mbq.model.train import TRAIN_PRESETS, Trajectories, train_world_model, training_trajectories

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny_data() -> Trajectories:
    return training_trajectories(TRAIN_PRESETS["tiny"].data, img_size=16)


def test_tiny_trains_end_to_end_and_its_losses_go_down(tiny_data):
    r = train_world_model("tiny", tiny_data, seed=0)
    m = r.metrics
    enc, pred = m["encoder_loss_curve"], m["predictor_loss_curve"]
    assert enc[-1] < 0.8 * enc[0]
    assert pred[-1] < 0.8 * pred[0]
    # the second pass (loss along 2-step rollouts) ran from the one-step model and was measured
    assert m["tune_predictor_steps"] > 0 and all(v == v for v in m["tune_predictor_loss_curve"])
    assert m["tune_predictor_val_loss"] == m["tune_predictor_val_loss"]
    assert m["n_train"] + m["n_val"] == tiny_data.images.shape[0]
    roll = m["rollout"]
    assert len(roll["pos_err_px"]) == TRAIN_PRESETS["tiny"].eval_steps
    assert all(v == v for v in roll["visual_mse"])  # finite, measured
    assert r.dataset_hash == tiny_data.content_hash and r.wall_time_s > 0
    assert not r.model.training
    # the statistics come from the data (training split), not the identity
    assert abs(r.model.normalization.proprio_mean[0] - float(tiny_data.proprio[..., 0].mean())) < 5.0
    assert all(p.requires_grad for p in r.model.parameters())


def test_training_is_deterministic_for_a_seed_and_the_cli_reproduces_it(tiny_data, tmp_path):
    tc = dataclasses.replace(TRAIN_PRESETS["tiny"], enc_epochs=1, pred_epochs=1)
    a = train_world_model("tiny", tiny_data, config=tc, seed=3)
    b = train_world_model("tiny", tiny_data, config=tc, seed=3)
    c = train_world_model("tiny", tiny_data, config=tc, seed=4)
    sa, sb, sc = a.model.state_dict(), b.model.state_dict(), c.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)

    runner = CliRunner()
    res = runner.invoke(app, ["train", "--preset", "tiny", "--seed", "3", "--epochs", "1", "--out", str(tmp_path / "ck")])
    assert res.exit_code == 0, res.output
    assert "training took" in res.output and "held-out" in res.output
    cli_model = load_model(tmp_path / "ck")
    tc_cli = dataclasses.replace(TRAIN_PRESETS["tiny"], pred_epochs=1)
    d = train_world_model("tiny", tiny_data, config=tc_cli, seed=3)
    sd, scli = d.model.state_dict(), cli_model.state_dict()
    assert all(torch.equal(sd[k], scli[k]) for k in sd)
    assert cli_model.info["train_command"].startswith("mbq train --preset tiny --seed 3")

    res = runner.invoke(app, ["models", "show", str(tmp_path / "ck")])
    assert res.exit_code == 0, res.output
    assert cli_model.info["weight_hash"] in res.output
    assert "predictor" in res.output and "encoder" in res.output


def test_models_show_sizes_a_preset_without_weights():
    res = CliRunner().invoke(app, ["models", "show", "dinowm"])
    assert res.exit_code == 0, res.output
    assert "21,233,664" in res.output and "19,857,408" in res.output and "53,736,023" in res.output


def test_bad_training_input_is_one_clear_error(tiny_data, tmp_path):
    with pytest.raises(InputError, match="px"):
        train_world_model("wall-small", tiny_data)  # 16 px data for a 32 px model
    res = CliRunner().invoke(app, ["train", "--preset", "nope"])
    assert res.exit_code == 1
    assert "tiny" in res.output and "wall-small" in res.output


def test_dino_pretraining_runs_in_the_pipeline_deterministically_and_records_the_block_share(tiny_data):
    from mbq.model.corpus import CorpusSpec
    from mbq.model.pretrain import DinoSpec

    tc = dataclasses.replace(
        TRAIN_PRESETS["tiny"], enc_objective="dino", corpus=CorpusSpec(size=160, seed=1),
        dino=DinoSpec(prototypes=32, head_hidden=16, head_bottleneck=8, n_local=2), enc_batch=32,
        enc_epochs=1, pred_epochs=0.5, tune_epochs=0,
    )
    a = train_world_model("tiny", tiny_data, config=tc, seed=2)
    b = train_world_model("tiny", tiny_data, config=tc, seed=2)
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    m = a.metrics
    assert m["encoder_steps"] == (160 - 16) // 32 and len(m["encoder_loss_curve"]) == m["encoder_steps"]
    assert 0 < m["encoder_block_share"] < 1 and m["corpus_size"] == 160
    assert m["train_config"]["enc_objective"] == "dino" and m["train_config"]["corpus"]["size"] == 160
    # the encoder kept is the EMA teacher, not the initial one
    init = build_model("tiny", seed=2).encoder.state_dict()
    assert any(not torch.equal(init[k], v) for k, v in a.model.encoder.state_dict().items())
    with pytest.raises(Exception, match="enc_objective"):
        dataclasses.replace(tc, enc_objective="mae")
