"""Checkpoints: bit-exact round trip, integrity errors, no unpickling, and the shipped default model."""

from __future__ import annotations

import json
import pickle
import tomllib
from pathlib import Path

import pytest
import torch

from mbq.errors import ConfigError, IntegrityError, UnknownNameError
from mbq.model import (
    PRESETS,
    ModelConfig,
    Normalization,
    build_model,
    default_model_path,
    load_checkpoint,
    load_model,
    param_counts,
    read_metadata,
    save_checkpoint,
    weight_hash,
)


def _saved(tmp_path: Path) -> tuple[torch.nn.Module, Path]:
    norm = Normalization((0.1, -0.2), (0.7, 0.8), (31.0, 33.0), (12.0, 14.0))
    m = build_model("tiny", seed=7, norm=norm)
    folder = save_checkpoint(m, tmp_path / "ck", seed=7, dataset_hash="abc", metrics={"loss": 0.5})
    return m, folder


def test_round_trip_is_bit_exact(tmp_path):
    m, folder = _saved(tmp_path)
    back = load_model(folder)
    a, b = m.state_dict(), back.state_dict()
    assert set(a) == set(b)
    assert all(torch.equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a)
    assert back.config == m.config and back.normalization == m.normalization
    assert back.info["weight_hash"] == weight_hash(a) == weight_hash(b)
    assert back.info["seed"] == 7 and back.info["dataset_hash"] == "abc" and back.info["metrics"] == {"loss": 0.5}
    assert not back.training
    # any of the three ways to name the checkpoint works
    for ref in (folder / "model.json", folder / "model.safetensors"):
        assert load_checkpoint(ref).info["weight_hash"] == back.info["weight_hash"]
    imgs = torch.randint(0, 256, (3, 16, 16, 3), dtype=torch.uint8)
    prop = torch.rand(3, 2) * 40 + 10
    acts = torch.randn(3, 4, 10)
    m.eval()
    with torch.no_grad():
        assert torch.equal(m.rollout(m.encode(imgs, prop), acts).visual, back.rollout(back.encode(imgs, prop), acts).visual)


def test_saving_twice_gives_identical_files(tmp_path):
    m = build_model("tiny", seed=1)
    f1 = save_checkpoint(m, tmp_path / "a", seed=1)
    f2 = save_checkpoint(m, tmp_path / "b", seed=1)
    assert (f1 / "model.safetensors").read_bytes() == (f2 / "model.safetensors").read_bytes()
    assert (f1 / "model.json").read_text() == (f2 / "model.json").read_text()


def test_a_tampered_weight_file_is_refused(tmp_path):
    _, folder = _saved(tmp_path)
    w = folder / "model.safetensors"
    data = bytearray(w.read_bytes())
    data[-3] ^= 0x01  # one bit of one weight
    w.write_bytes(bytes(data))
    with pytest.raises(IntegrityError, match="sha256"):
        load_model(folder)


def test_a_truncated_weight_file_is_refused(tmp_path):
    _, folder = _saved(tmp_path)
    w = folder / "model.safetensors"
    w.write_bytes(w.read_bytes()[:-100])
    with pytest.raises(IntegrityError):
        load_model(folder)


def test_a_pickle_in_place_of_the_weights_is_never_unpickled(tmp_path):
    _, folder = _saved(tmp_path)
    marker = tmp_path / "pwned"

    class Boom:
        def __reduce__(self):
            import os

            return (os.system, (f"touch {marker}",))

    blob = pickle.dumps(Boom())
    (folder / "model.safetensors").write_bytes(blob)
    # Even with a matching recorded hash the file is parsed as safetensors, never unpickled.
    meta = json.loads((folder / "model.json").read_text())
    import hashlib

    meta["file_sha256"] = hashlib.sha256(blob).hexdigest()
    (folder / "model.json").write_text(json.dumps(meta))
    with pytest.raises(IntegrityError):
        load_model(folder)
    assert not marker.exists()


def test_weights_that_do_not_fit_the_configuration_are_refused(tmp_path):
    _, folder = _saved(tmp_path)
    meta = json.loads((folder / "model.json").read_text())
    meta["config"]["encoder"]["dim"] = 24
    meta["config"]["encoder"]["heads"] = 2
    (folder / "model.json").write_text(json.dumps(meta))
    with pytest.raises(IntegrityError, match="does not fit"):
        load_model(folder)


def test_a_missing_or_foreign_sidecar_is_refused(tmp_path):
    _, folder = _saved(tmp_path)
    (folder / "model.json").write_text("{not json")
    with pytest.raises(IntegrityError):
        load_model(folder)
    (folder / "model.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(IntegrityError):
        read_metadata(folder)
    (folder / "model.json").unlink()
    with pytest.raises(IntegrityError):
        load_model(folder)


def test_an_unknown_reference_lists_what_is_valid(tmp_path):
    with pytest.raises(UnknownNameError, match="default"):
        load_model(tmp_path / "nowhere")


def test_config_round_trips_and_rejects_what_it_does_not_know():
    for cfg in PRESETS.values():
        assert ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    d = PRESETS["tiny"].to_dict()
    d["encoder"]["colour"] = "red"
    with pytest.raises(ConfigError, match="colour"):
        ModelConfig.from_dict(d)
    d = PRESETS["tiny"].to_dict()
    d["version"] = 99
    with pytest.raises(ConfigError, match="newer"):
        ModelConfig.from_dict(d)
    with pytest.raises(ConfigError):
        ModelConfig.from_dict({"encoder": {"dim": 10, "heads": 3}})


# ----- the shipped default model -----------------------------------------------------------------------


# The weights `mbq train --preset wall-dino --seed 0 --threads 1` made (issue 16); a rerun in a fresh
# process reproduced them bit for bit. Changing the shipped model means changing this line.
DEFAULT_WEIGHT_HASH = "29136fce9d557622"


def test_the_shipped_default_model_loads_and_matches_its_record():
    folder = default_model_path()
    assert (folder / "model.safetensors").stat().st_size < 5 * 2**20  # a few MB at most
    m = load_model("default")
    meta = read_metadata(folder)
    assert weight_hash(m.state_dict()) == meta["weight_hash"]
    assert meta["weight_hash"].startswith(DEFAULT_WEIGHT_HASH)
    assert meta["train_command"].startswith("mbq train --preset wall-dino --seed 0")
    assert meta["metrics"]["train_config"]["enc_objective"] == "dino"
    assert m.config == PRESETS["wall-dino"]
    assert m.config.encoder.depth == 12
    c = param_counts(m)
    assert 0.5 <= c["encoder"]["linear"] / c["predictor"]["linear"] <= 2.0
    assert m.encoder.pos_embed.shape == (1, 17, 48)
    assert m.predictor.pos_embedding.shape == (1, 16, 68)
    # trained: statistics from data, a recorded seed, dataset and held-out rollout error
    assert m.normalization != Normalization.identity(m.config)
    assert meta["seed"] is not None and meta["dataset_hash"]
    assert meta["metrics"]["rollout"]["pos_err_px"]
    z = m.encode(torch.full((2, 32, 32, 3), 255, dtype=torch.uint8), torch.tensor([[10.0, 10.0], [50.0, 50.0]]))
    out = m.rollout(z, torch.zeros(2, 3, 10))
    assert out.visual.shape == (2, 4, 16, 48) and torch.isfinite(out.visual).all()


def test_the_package_data_ships_the_default_model():
    root = Path(__file__).resolve().parents[1]
    conf = tomllib.loads((root / "pyproject.toml").read_text())
    assert "assets/**/*" in conf["tool"]["setuptools"]["package-data"]["mbq"]
    assert (root / "mbq" / "assets" / "default" / "model.json").is_file()
