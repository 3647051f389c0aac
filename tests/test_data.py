"""The Wall dataset generator: recipe, door episodes, statistics, file format and integrity, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats as sps
from typer.testing import CliRunner

from mbq.cli import app
from mbq.env import render_batch, rollout_batch
from mbq.env.data import compute_stats, generate_dataset, load_dataset, save_dataset
from mbq.errors import IntegrityError, InputError

runner = CliRunner()


@pytest.fixture(scope="module")
def small():
    return generate_dataset(120, 16, seed=4, door_share=0.5)


def test_shapes_and_dtypes(small):
    ds = small
    assert ds.visual.shape == (120, 17, 32, 32, 3) and ds.visual.dtype == np.uint8
    assert ds.states.shape == (120, 17, 2) and ds.states.dtype == np.float64
    assert ds.proprio.dtype == np.float32
    assert ds.actions.shape == (120, 16, 2) and ds.actions.dtype == np.float32
    assert ds.layouts.tolist() == [[32, 30]] * 120
    assert int(ds.door.sum()) == 60


def test_states_replay_from_the_stored_actions_and_images_match(small):
    ds = small
    traj = rollout_batch(ds.states[:, 0], ds.actions.astype(np.float64))
    np.testing.assert_array_equal(traj, ds.states)
    np.testing.assert_array_equal(render_batch(ds.states[5], 32), ds.visual[5])


def test_random_walk_recipe():
    """Step lengths: truncated normal on [0.2, 1.8]; headings: bias + von Mises(kappa 5) noise."""
    ds = generate_dataset(400, 16, seed=1, door_share=0.0, img_size=8)
    a = ds.actions.astype(np.float64)
    lengths = np.hypot(a[..., 0], a[..., 1]).ravel()
    assert lengths.min() >= 0.2 - 1e-6 and lengths.max() <= 1.8 + 1e-6
    tn = sps.truncnorm((0.2 - 1) / 0.4, (1.8 - 1) / 0.4, loc=1.0, scale=0.4)
    assert sps.kstest(lengths, tn.cdf).pvalue > 1e-3
    heading = np.arctan2(a[..., 1], a[..., 0])
    # the noise around each episode's circular mean heading has the spread of von Mises(5)
    mean = np.angle(np.exp(1j * heading).mean(axis=1, keepdims=True))
    dev = np.angle(np.exp(1j * (heading - mean))).ravel()
    assert abs(dev.std() - sps.vonmises(5.0).std()) < 0.03
    # bias headings cover the circle
    assert np.histogram(mean, bins=4, range=(-np.pi, np.pi))[0].min() > 60


def test_door_episodes_pass_through_the_door(small):
    ds = small
    door = ds.door.astype(bool)
    assert ds.crossed[door].all()
    assert int(ds.meta["door_crossed"]) == int(door.sum())
    w = ds.layouts[:, 0:1]
    x = ds.states[..., 0]
    # they start in a room, not in the passage
    assert np.all((x[door, 0] < w[door, 0] - 3) | (x[door, 0] > w[door, 0] + 3))


def test_door_episodes_cross_with_random_layouts_and_short_episodes():
    ds = generate_dataset(200, 10, seed=2, door_share=1.0, random_layout=True, img_size=8)
    assert ds.crossed.mean() >= 0.95
    assert len({tuple(r) for r in ds.layouts.tolist()}) > 50
    assert ds.meta["layout"] == "random"


def test_stats_are_those_of_the_data(small):
    ds = small
    st = ds.stats
    np.testing.assert_allclose(st.action_mean, ds.actions.reshape(-1, 2).mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st.action_std, ds.actions.reshape(-1, 2).std(0), rtol=1e-5)
    np.testing.assert_allclose(st.proprio_mean, ds.states.reshape(-1, 2).mean(0), rtol=1e-5)
    np.testing.assert_allclose(st.proprio_std, ds.states.reshape(-1, 2).std(0), rtol=1e-5)
    # a constant coordinate gets std 1, not 0
    const = compute_stats(np.zeros((2, 3, 2)), np.ones((2, 4, 2)))
    assert const.action_std.tolist() == [1.0, 1.0] and const.proprio_mean.tolist() == [1.0, 1.0]


def test_same_seed_same_data_other_seed_other_data():
    a = generate_dataset(20, 8, seed=9, img_size=8)
    b = generate_dataset(20, 8, seed=9, img_size=8)
    c = generate_dataset(20, 8, seed=10, img_size=8)
    assert a.content_hash == b.content_hash
    np.testing.assert_array_equal(a.visual, b.visual)
    assert a.content_hash != c.content_hash


def test_save_load_round_trip(tmp_path, small):
    path = tmp_path / "d.safetensors"
    digest = save_dataset(small, path)
    back = load_dataset(path)
    assert digest == back.content_hash == back.meta["content_hash"] == small.content_hash
    for name in ("visual", "states", "actions", "layouts", "door", "crossed"):
        np.testing.assert_array_equal(getattr(back, name), getattr(small, name))
    np.testing.assert_array_equal(back.stats.action_std, small.stats.action_std)
    assert back.meta["seed"] == "4" and back.meta["episodes"] == "120"


def test_tampered_or_truncated_files_are_refused(tmp_path):
    ds = generate_dataset(10, 4, seed=0, img_size=8)
    path = tmp_path / "d.safetensors"
    save_dataset(ds, path)
    raw = bytearray(path.read_bytes())
    raw[-5] ^= 0xFF  # one byte of the last tensor
    (tmp_path / "tampered.safetensors").write_bytes(bytes(raw))
    with pytest.raises(IntegrityError, match="content hash"):
        load_dataset(tmp_path / "tampered.safetensors")
    (tmp_path / "short.safetensors").write_bytes(bytes(raw[: len(raw) // 2]))
    with pytest.raises(IntegrityError):
        load_dataset(tmp_path / "short.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a dataset")
    with pytest.raises(IntegrityError):
        load_dataset(tmp_path / "junk.safetensors")
    with pytest.raises(InputError, match="does not exist"):
        load_dataset(tmp_path / "missing.safetensors")


@pytest.mark.parametrize(
    "kwargs,msg",
    [({"episodes": 0}, "episodes"), ({"length": 0}, "length"), ({"door_share": 1.5}, "door_share"),
     ({"seed": -1}, "seed"), ({"random_layout": True, "layout": (32, 30)}, "not both"), ({"layout": (5, 5)}, "wall_x")],
)
def test_bad_arguments(kwargs, msg):
    args = {"episodes": 4, "length": 4, "seed": 0, "img_size": 8, **kwargs}
    with pytest.raises(InputError, match=msg):
        generate_dataset(**args)


def test_progress_callback_reaches_the_end():
    seen = []
    generate_dataset(6, 3, seed=0, img_size=8, progress=lambda stage, done, total: seen.append((stage, done, total)))
    assert ("simulate", 6, 6) in seen and seen[-1] == ("render", 24, 24)


def test_cli_data_wall(tmp_path):
    out = tmp_path / "w.safetensors"
    r = runner.invoke(app, ["data", "wall", "--episodes", "12", "--length", "6", "--seed", "3", "--out", str(out),
                            "--img-size", "16", "--door-share", "0.5", "--random-layout"])
    assert r.exit_code == 0, r.output
    assert "content hash" in r.output and "door episodes 6" in r.output
    ds = load_dataset(out)
    assert ds.visual.shape == (12, 7, 16, 16, 3) and ds.meta["random_layout"] == "true"
    assert ds.content_hash in r.output


def test_cli_data_wall_rejects_bad_values(tmp_path):
    r = runner.invoke(app, ["data", "wall", "--episodes", "0", "--out", str(tmp_path / "x")])
    assert r.exit_code != 0
    r = runner.invoke(app, ["data", "wall", "--door-share", "2", "--out", str(tmp_path / "x")])
    assert r.exit_code != 0 and not (tmp_path / "x").exists()


def test_cli_env_render(tmp_path):
    acts = tmp_path / "a.json"
    acts.write_text(json.dumps([[1.0, 0.0]] * 8))
    out = tmp_path / "w.png"
    r = runner.invoke(app, ["env", "render", "--start", "12,30", "--goal", "40,30", "--actions", str(acts), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "after 8 actions at (28.00, 30.00)" in r.output.replace("\n", " ")  # 12 + 8 * 2


@pytest.mark.parametrize(
    "args,msg",
    [(["--start", "30,10", "--goal", "40,30"], "inside the wall"),
     (["--start", "12", "--goal", "40,30"], "two numbers"),
     (["--start", "12,30", "--goal", "40,30", "--layout", "99,30"], "wall_x"),
     (["--start", "12,30", "--goal", "nan,30"], "finite")],
)
def test_cli_env_render_bad_input(tmp_path, args, msg):
    r = runner.invoke(app, ["env", "render", *args, "--out", str(tmp_path / "x.png")])
    assert r.exit_code == 1
    assert msg in r.output


def test_cli_env_render_bad_actions_file(tmp_path):
    bad = tmp_path / "a.json"
    bad.write_text(json.dumps([[1, 2, 3]]))
    r = runner.invoke(app, ["env", "render", "--start", "12,30", "--goal", "40,30", "--actions", str(bad)])
    assert r.exit_code == 1 and "action 0" in r.output
