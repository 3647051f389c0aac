"""`mbq import dinowm`: synthetic DINO-WM runs (whole pickled modules at DINO-WM's import paths, written
by tests/helpers/dinowm_testdata.py and then deleted) import into mbq models that compute what the originals
computed; bad runs stop with one clear error."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from helpers.dinowm_testdata import Tiny, hydra_text, make_run
from mbq.errors import ConfigError, InputError, UnsafePickleError
from mbq.ingest import dinowm as ing
from mbq.ingest.dinowm import parse_yaml
from mbq.plan.protocol import Latent

runner = CliRunner()


@pytest.fixture(scope="module")
def run3(tmp_path_factory):
    """A run with num_hist 3 (so the frame-causal mask matters) and a VQ-VAE decoder."""
    return make_run(tmp_path_factory.mktemp("run3"), Tiny(num_hist=3), seed=1)


@pytest.fixture(scope="module")
def run1(tmp_path_factory):
    """A run with num_hist 1 and no decoder (has_decoder: false)."""
    s = Tiny(num_hist=1)
    text = hydra_text(s).replace("has_decoder: true", "has_decoder: false")
    return make_run(tmp_path_factory.mktemp("run1"), s, seed=2, with_decoder=False, hydra_override=text)


def _copy(run, tmp_path: Path) -> Path:
    dst = tmp_path / "run_copy"
    shutil.copytree(run.run_dir, dst)
    return dst


def _close(a: torch.Tensor, b: torch.Tensor) -> None:
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


# -- the YAML subset ------------------------------------------------------------------------------


def test_yaml_reader_agrees_with_pyyaml_on_hydra_files():
    import yaml  # mbq reads hydra.yaml with PyYAML's safe loader, stricter (duplicates, anchors, tags refused)
    for text in (hydra_text(Tiny()), hydra_text(Tiny(num_hist=1, img_size=224))):
        assert parse_yaml(text) == yaml.safe_load(text)
    extra = "a:\n  - x: 1\n    y: [1, 2.5e-3, 'q''s']\n  - - 3\n    - null\nb: |\n  two\n  lines\nc: {k: v, n: -4}\n"
    assert parse_yaml(extra) == yaml.safe_load(extra)


@pytest.mark.parametrize(
    "text, line",
    [("a: 1\n  b: 2\n", 2), ("a: 1\na: 2\n", 2), ("a: [1, 2\n", 1), ("a: &anchor 1\n", 1), ("a: 'open\n", 1)],
)
def test_yaml_reader_reports_the_line_of_bad_input(text, line):
    with pytest.raises(ConfigError, match=f"line {line}"):
        parse_yaml(text, "hydra.yaml")


# -- configuration ----------------------------------------------------------------------------------


def test_wall_hydra_settings_give_the_dinowm_preset_shapes(tmp_path):
    from mbq.model import PRESETS, build_model

    wall = Tiny(img_size=224, frameskip=5, action_emb_dim=10, proprio_emb_dim=10, num_hist=1, pred_depth=6,
                pred_heads=16, pred_mlp=2048, dec_channel=384, dec_res_blocks=4, dec_res_channel=128, n_embed=2048)
    (tmp_path / "hydra.yaml").write_text(hydra_text(wall))
    settings = ing.read_hydra(tmp_path / "hydra.yaml")
    assert settings.encoder_img_size == 196
    cfg = ing.config_from_hydra(settings, name="dinowm")
    ours = build_model(cfg, device="meta").state_dict()
    preset = build_model("dinowm", device="meta").state_dict()
    assert {k: tuple(v.shape) for k, v in ours.items()} == {k: tuple(v.shape) for k, v in preset.items()}
    assert sum(v.numel() for v in ours.values()) == 53_736_023
    assert ours["predictor.pos_embedding"].shape == (1, 196, 404)
    assert ours["encoder.pos_embed"].shape == (1, 1370, 384)
    assert cfg == PRESETS["dinowm"]  # the same configuration, not only the same shapes


@pytest.mark.parametrize(
    "edit, message",
    [
        (("\nnum_hist: 3\n", "\n"), "missing setting 'num_hist'"),
        (("concat_dim: 1", "concat_dim: 0"), "concat_dim is 0"),
        (("frameskip: 2", "frameskip: two"), "setting 'frameskip' is 'two'"),
        (("_target_: models.dino.DinoV2Encoder", "_target_: models.resnet.ResNet18"), "not DINOv2"),
    ],
)
def test_bad_hydra_settings_are_named(tmp_path, edit, message):
    text = hydra_text(Tiny()).replace(*edit)
    (tmp_path / "hydra.yaml").write_text(text)
    with pytest.raises(ConfigError, match=message):
        ing.read_hydra(tmp_path / "hydra.yaml")


# -- the import -------------------------------------------------------------------------------------


def test_imported_model_computes_what_the_original_modules_computed(run3, tmp_path):
    from mbq.model import load_model

    res = ing.import_dinowm(run3.run_dir, run3.dinov2, tmp_path / "m", stats=run3.stats, stats_source="test")
    model = load_model(tmp_path / "m")
    s = run3.sizes
    assert model.config.num_hist == 3 and model.config.encoder.img_size == (s.img_size // 16) * s.patch
    with torch.no_grad():
        _close(model.predictor(run3.inputs["predictor"]), run3.outputs["predictor"])
        _close(model.proprio_encoder(run3.inputs["proprio"]), run3.outputs["proprio"])
        _close(model.action_encoder(run3.inputs["action"]), run3.outputs["action"])
        zmap = run3.inputs["decoder"]
        _close(model.decoder(zmap.flatten(2).transpose(1, 2)), run3.outputs["decoder"])
        # DINO-WM's rollout (tests/helpers/dinowm_testdata.dinowm_rollout) from the same first frame
        vis0 = run3.inputs["rollout_visual0"]
        p0 = model.proprio_encoder(run3.inputs["proprio"])
        out = model.rollout(Latent(vis0, p0), run3.inputs["action"])
    _close(out.visual, run3.outputs["rollout_visual"])
    _close(out.proprio, run3.outputs["rollout_proprio"])
    # every tensor came from the sources unchanged
    sd = model.state_dict()
    dino = torch.load(run3.dinov2, weights_only=True)  # a plain state dict: torch's safe loader can read it
    for k, v in dino.items():
        assert torch.equal(sd[f"encoder.{k}"], v), k
    for group, state in run3.module_state.items():
        for k, v in state.items():
            assert torch.equal(sd[f"{group}.{k}"], v), f"{group}.{k}"
    # provenance
    prov = json.loads((tmp_path / "m" / "model.json").read_text())["provenance"]
    assert prov["epoch"] == run3.epoch == 7
    assert prov["files"]["hydra.yaml"]["sha256"] == ing.sha256_file(run3.run_dir / "hydra.yaml")
    assert prov["files"]["checkpoints/model_latest.pth"]["sha256"] == ing.sha256_file(
        run3.run_dir / "checkpoints" / "model_latest.pth")
    assert prov["files"]["dinov2"]["sha256"] == ing.sha256_file(run3.dinov2)
    assert any("AcceleratedOptimizer" in d for d in prov["dropped"])
    norm = model.normalization.to_dict()
    for k, v in run3.stats.items():
        assert norm[k] == pytest.approx(v), k
    assert res.weight_hash == model.info["weight_hash"]


def test_run_without_decoder_and_num_hist_1(run1, tmp_path):
    from mbq.model import load_model

    ing.import_dinowm(run1.run_dir, run1.dinov2, tmp_path / "m", stats=run1.stats)
    model = load_model(tmp_path / "m")
    assert model.decoder is None and model.config.num_hist == 1
    with torch.no_grad():
        _close(model.predictor(run1.inputs["predictor"]), run1.outputs["predictor"])


def test_dinov2_as_safetensors(run1, tmp_path):
    from safetensors.torch import save_file

    sd = torch.load(run1.dinov2, weights_only=True)
    st = tmp_path / "dinov2.safetensors"
    save_file({k: v.contiguous() for k, v in sd.items()}, str(st))
    a = ing.import_dinowm(run1.run_dir, run1.dinov2, tmp_path / "a", stats=run1.stats)
    b = ing.import_dinowm(run1.run_dir, st, tmp_path / "b", stats=run1.stats)
    assert a.weight_hash == b.weight_hash


def test_missing_stats_stop_with_one_clear_error(run1, tmp_path):
    with pytest.raises(InputError, match="normalisation statistics are missing.*--stats FILE.*--dataset DIR"):
        ing.import_dinowm(run1.run_dir, run1.dinov2, tmp_path / "m")
    assert not (tmp_path / "m").exists()


def test_shape_mismatch_names_the_tensor(run1, tmp_path):
    run_dir = _copy(run1, tmp_path)
    hy = run_dir / "hydra.yaml"
    hy.write_text(hy.read_text().replace("mlp_dim: 32", "mlp_dim: 48"))
    with pytest.raises(InputError, match=r"tensor transformer\.layers\.0\.1\.net\.1\.weight .*\[32, \d+\].*\[48, \d+\]"):
        ing.import_dinowm(run_dir, run1.dinov2, tmp_path / "m", stats=run1.stats)
    # a DINOv2 file with one tensor of the wrong shape
    sd = torch.load(run1.dinov2, weights_only=True)
    sd["blocks.1.mlp.fc2.weight"] = torch.zeros(3, 3)
    bad = tmp_path / "bad_dinov2.pth"
    torch.save(sd, bad)
    with pytest.raises(InputError, match=r"blocks\.1\.mlp\.fc2\.weight"):
        ing.import_dinowm(run1.run_dir, bad, tmp_path / "m2", stats=run1.stats)
    # a whole pickled module instead of a state dict is refused, with what to do instead
    torch.save(torch.nn.Linear(2, 2), bad)
    with pytest.raises(UnsafePickleError, match=r"Linear.*plain state dict"):
        ing.read_dinov2(bad)
    # and hydra.yaml disagreeing with the pickled modules on something shapes cannot show
    hy.write_text(run1.run_dir.joinpath("hydra.yaml").read_text().replace("heads: 2", "heads: 4"))
    with pytest.raises(InputError, match="heads"):
        ing.import_dinowm(run_dir, run1.dinov2, tmp_path / "m3", stats=run1.stats)


def test_checkpoint_with_a_shell_command_is_refused(run1, tmp_path):
    import os

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {tmp_path / 'pwned'}",))

    run_dir = _copy(run1, tmp_path)
    torch.save({"epoch": 1, "predictor": Evil()}, run_dir / "checkpoints" / "model_latest.pth")
    with pytest.raises(UnsafePickleError, match="refused global"):
        ing.import_dinowm(run_dir, run1.dinov2, tmp_path / "m", stats=run1.stats)
    stats = tmp_path / "stats.json"
    stats.write_text(json.dumps(run1.stats))
    from mbq.cli import app

    r = runner.invoke(app, ["import", "dinowm", str(run_dir), "--dinov2", str(run1.dinov2), "--stats", str(stats)])
    assert r.exit_code == 1
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "system" in lines[0], r.output
    assert not (tmp_path / "pwned").exists()


def test_stats_from_a_dataset_folder(tmp_path):
    g = torch.Generator().manual_seed(3)
    states = torch.randn(5, 9, 2, generator=g) * 10 + 30
    actions = torch.randn(5, 8, 2, generator=g)
    d = tmp_path / "data"
    d.mkdir()
    torch.save(states, d / "states.pth")
    torch.save(actions, d / "actions.pth")
    got = ing.stats_from_dataset(d)
    assert got["proprio_mean"] == pytest.approx(states.reshape(-1, 2).double().mean(0).tolist())
    assert got["action_std"] == pytest.approx(actions.reshape(-1, 2).double().std(0).tolist())
    # with seq_lengths only the valid prefix of each trajectory counts
    torch.save(torch.tensor([8, 3, 5, 8, 1]), d / "seq_lengths.pth")
    got = ing.stats_from_dataset(d)
    rows = torch.cat([actions[i, :n] for i, n in enumerate([8, 3, 5, 8, 1])]).double()
    assert got["action_mean"] == pytest.approx(rows.mean(0).tolist())
    # the files are read as tensors only: a pickled module is refused
    (d / "seq_lengths.pth").unlink()
    torch.save(torch.nn.Linear(2, 2), d / "states.pth")
    with pytest.raises(UnsafePickleError):
        ing.stats_from_dataset(d)


def test_stats_file_errors(tmp_path):
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"action_mean": [0, 0], "action_std": [1, 0], "proprio_mean": [0, 0], "proprio_std": [1, 1]}))
    with pytest.raises(InputError, match="action_std must be positive"):
        ing.stats_from_file(f)
    f.write_text(json.dumps({"action_mean": [0, 0]}))
    with pytest.raises(InputError, match="lacks action_std, proprio_mean, proprio_std"):
        ing.stats_from_file(f)


def test_cli_imports_registers_and_refuses_to_overwrite(run1, tmp_path):
    from mbq.cli import app
    from mbq.db import open_registry
    from mbq.model import load_model

    stats = tmp_path / "stats.json"
    stats.write_text(json.dumps(run1.stats))
    args = ["import", "dinowm", str(run1.run_dir), "--dinov2", str(run1.dinov2), "--stats", str(stats), "--name", "wall-real"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    folder = tmp_path / "home" / "models" / "wall-real"  # MBQ_HOME is tmp_path/home (conftest)
    assert (folder / "model.safetensors").is_file() and "wall-real" in r.output
    reg = open_registry(tmp_path / "mbq.db")
    try:
        assert Path(reg.model_paths()["wall-real"]) == folder.resolve()
    finally:
        reg.close()
    assert load_model(folder).config.name == "wall-real"
    r = runner.invoke(app, args)
    assert r.exit_code == 1 and "already holds a checkpoint" in r.output
    r = runner.invoke(app, ["import", "dinowm", str(run1.run_dir), "--dinov2", str(run1.dinov2), "--name", "x"])
    assert r.exit_code == 1 and "statistics are missing" in r.output


def test_unlisted_optimiser_classes_can_be_dropped_without_running_them(run1, tmp_path, monkeypatch):
    import sys
    import types

    marker = tmp_path / "ran"

    class Sched:  # an accelerate class mbq does not list; its code must never run on load
        def __setstate__(self, state):
            marker.touch()

    mod = types.ModuleType("accelerate_extra")
    Sched.__module__, Sched.__qualname__ = mod.__name__, "Sched"
    mod.Sched = Sched
    monkeypatch.setitem(sys.modules, mod.__name__, mod)
    s = Sched()
    s.lr = 0.1
    ck = _copy(run1, tmp_path) / "checkpoints" / "model_latest.pth"
    torch.save({"epoch": 1, "sched": s}, ck)
    monkeypatch.delitem(sys.modules, mod.__name__)
    with pytest.raises(UnsafePickleError, match=r"refused global accelerate_extra\.Sched"):
        ing.read_checkpoint(ck)
    with pytest.raises(InputError, match="no 'predictor' module"):  # admitted, dropped, and nothing else there
        ing.read_checkpoint(ck, extra_dropped=("accelerate_extra.Sched",))
    assert not marker.exists()


def test_device_cuda_without_cuda_is_a_clear_error(run1, tmp_path):
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    with pytest.raises(InputError, match="no CUDA device"):
        ing.import_dinowm(run1.run_dir, run1.dinov2, tmp_path / "m", stats=run1.stats, device="cuda")


def test_unresolved_interpolations_are_followed(tmp_path):
    text = hydra_text(Tiny()).replace("\nnum_hist: 3\n", "\nnum_hist: ${model.num_hist}\n")
    text = text.replace("  num_hist: 3\n", "  num_hist: 3\n", 1)
    (tmp_path / "hydra.yaml").write_text(text)
    assert ing.read_hydra(tmp_path / "hydra.yaml").num_hist == 3


from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_YAML_ALPHABET = st.sampled_from(list("ab: -'\"[]{},#|>&*!\n  0123.e+_$") + ["\n  ", "\n- ", ": ", "null", "true"])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(_YAML_ALPHABET, max_size=60).map("".join) | st.text(max_size=80))
def test_any_yaml_text_parses_or_raises_a_config_error(tmp_path, text):
    try:
        parse_yaml(text)
    except ConfigError:
        pass
    (tmp_path / "hydra.yaml").write_text(text, encoding="utf-8")
    try:
        ing.read_hydra(tmp_path / "hydra.yaml")
    except (ConfigError, InputError):
        pass


def _dinov2_reference(sd: dict, x: torch.Tensor, heads: int) -> torch.Tensor:
    """DINOv2's forward_features(x)["x_norm_patchtokens"] written out from its state dict.

    x: (B, 3, H, W) normalised images. The stored position grid is resized the way DINOv2 does it:
    bicubic with scale factor (g + 0.1) / side.
    """
    import math

    import torch.nn.functional as F

    B = x.shape[0]
    p = sd["patch_embed.proj.weight"].shape[-1]
    tok = F.conv2d(x, sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"], stride=p).flatten(2).transpose(1, 2)
    tok = torch.cat([sd["cls_token"].expand(B, -1, -1), tok], dim=1)
    pos = sd["pos_embed"]
    n, dim = pos.shape[1] - 1, pos.shape[2]
    side, g = int(math.sqrt(n)), x.shape[-1] // p
    grid = pos[:, 1:].reshape(1, side, side, dim).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, scale_factor=((g + 0.1) / side, (g + 0.1) / side), mode="bicubic")
    tok = tok + torch.cat([pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, g * g, dim)], dim=1)
    i = 0
    while f"blocks.{i}.norm1.weight" in sd:
        b = lambda k: sd[f"blocks.{i}.{k}"]  # noqa: B023, E731
        h = F.layer_norm(tok, (dim,), b("norm1.weight"), b("norm1.bias"), eps=1e-6)
        q, k, v = F.linear(h, b("attn.qkv.weight"), b("attn.qkv.bias")).reshape(B, -1, 3, heads, dim // heads).permute(2, 0, 3, 1, 4)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(dim // heads), dim=-1) @ v
        tok = tok + b("ls1.gamma") * F.linear(att.transpose(1, 2).reshape(B, -1, dim), b("attn.proj.weight"), b("attn.proj.bias"))
        h = F.layer_norm(tok, (dim,), b("norm2.weight"), b("norm2.bias"), eps=1e-6)
        h = F.linear(F.gelu(F.linear(h, b("mlp.fc1.weight"), b("mlp.fc1.bias"))), b("mlp.fc2.weight"), b("mlp.fc2.bias"))
        tok = tok + b("ls2.gamma") * h
        i += 1
    return F.layer_norm(tok, (dim,), sd["norm.weight"], sd["norm.bias"], eps=1e-6)[:, 1:]


def test_imported_encoder_computes_dinov2_features(run1, tmp_path):
    from mbq.model import load_model

    ing.import_dinowm(run1.run_dir, run1.dinov2, tmp_path / "m", stats=run1.stats)
    model = load_model(tmp_path / "m")
    sd = torch.load(run1.dinov2, weights_only=True)
    side = model.img_size
    images = torch.randint(0, 256, (2, side, side, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(5))
    x = images.permute(0, 3, 1, 2).float() / 255.0
    x = (x - 0.5) / 0.5  # DINO-WM's normalisation
    with torch.no_grad():
        _close(model.encode_visual(images), _dinov2_reference(sd, x, heads=run1.sizes.enc_dim // 64))
