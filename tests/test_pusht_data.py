"""PushT data (mbq.env.pusht_data) and `mbq data pusht`: replayable, seeded, hashed, pushes the block."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from mbq.cli import app
from mbq.env import pusht as P
from mbq.env import pusht_data as D
from mbq.errors import IntegrityError, InputError


@pytest.fixture(scope="module")
def small() -> D.PushTDataset:
    return D.generate_dataset(12, 20, seed=3, img_size=16, scripted_share=0.5)


def test_states_are_the_stored_actions_replayed(small):
    assert small.states.shape == (12, 21, 7) and small.actions.shape == (12, 20, 2) and small.visual.shape == (12, 21, 16, 16, 3)
    # the stored start is the applied one; replaying from it adds one more substep, so rebuild from the
    # pre-apply starts: the generator draws them first from the seeded Generator
    rng = np.random.default_rng(3)
    rng.permutation(12)
    starts = D._draw_starts(rng, 12)
    np.testing.assert_array_equal(P.rollout_batch(starts, small.actions.astype(np.float64)), small.states)
    np.testing.assert_array_equal(small.visual[:, 4], P.render_batch(small.states[:, 4], 16))
    assert small.proprio.shape == (12, 21, 4)


def test_seeded_and_scripted_pushes_move_the_block(small):
    again = D.generate_dataset(12, 20, seed=3, img_size=16, scripted_share=0.5)
    assert again.content_hash == small.content_hash
    assert D.generate_dataset(12, 20, seed=4, img_size=16, scripted_share=0.5).content_hash != small.content_hash
    assert int(small.scripted.sum()) == 6
    moved = small.moved.astype(bool)
    assert moved.tolist() == D.moved_block(small.states).tolist()
    assert moved[small.scripted.astype(bool)].mean() > moved[~small.scripted.astype(bool)].mean()
    st = small.stats
    np.testing.assert_allclose(st.state_mean, small.states.reshape(-1, 7).mean(axis=0), rtol=1e-5)
    assert st.proprio_mean.tolist() == st.state_mean[[0, 1, 5, 6]].tolist()


def test_rendering_in_worker_processes_gives_the_same_dataset():
    # 52 x 21 = 1,092 frames: two render blocks, so two spawned workers each render one
    one = D.generate_dataset(52, 20, seed=5, img_size=16)
    two = D.generate_dataset(52, 20, seed=5, img_size=16, workers=2)
    assert two.content_hash == one.content_hash
    np.testing.assert_array_equal(two.visual, one.visual)
    with pytest.raises(InputError, match="workers"):
        D.generate_dataset(2, 3, workers=0)


def test_bursts_of_random_actions_replace_pushes_only_when_asked_for():
    def scripted_steps(ds):
        norms = np.linalg.norm(ds.actions.astype(np.float64), axis=-1)
        return norms[ds.scripted.astype(bool)]

    # scripted steps are capped at 25 px plus 3 px of noise; random ones (N(0, 20 px) per axis) are not
    pushes = D.generate_dataset(40, 30, seed=6, img_size=16, scripted_share=1.0)
    bursts = D.generate_dataset(40, 30, seed=6, img_size=16, scripted_share=1.0, burst_share=1.0)
    assert scripted_steps(pushes).max() < 0.42 and "burst_share" not in pushes.meta
    assert (scripted_steps(bursts) > 0.45).mean() > 0.01 and bursts.meta["burst_share"] == "1.0"
    # a burst starts at a contact point, so it still moves the block in most episodes
    assert bursts.moved.mean() > 0.5
    # b = 0 draws nothing extra: the data of earlier versions, byte for byte
    assert D.generate_dataset(12, 20, seed=3, img_size=16, scripted_share=0.5, burst_share=0.0).content_hash == (
        D.generate_dataset(12, 20, seed=3, img_size=16, scripted_share=0.5).content_hash
    )
    for bad in (-0.1, 1.5, True):
        with pytest.raises(InputError, match="burst_share"):
            D.generate_dataset(2, 3, burst_share=bad)


def test_moved_block_detects_pose_changes():
    s = np.zeros((3, 4, 7))
    s[:, :, 2:4] = 200.0
    s[1, 2, 2] += 1.5
    s[2, 3, 4] = 2 * np.pi - 0.005  # wraps: 0.005 rad, not moved
    assert D.moved_block(s).tolist() == [False, True, False]


def test_save_load_and_damage(small, tmp_path):
    path = tmp_path / "d.safetensors"
    digest = D.save_dataset(small, path)
    back = D.load_dataset(path)
    assert back.content_hash == digest == small.content_hash and back.meta["pymunk_version"]
    raw = bytearray(path.read_bytes())
    raw[-5] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(IntegrityError, match="content hash"):
        D.load_dataset(path)
    with pytest.raises(InputError, match="does not exist"):
        D.load_dataset(tmp_path / "none.safetensors")


def test_goals_are_25_steps_along_a_held_out_trajectory():
    g = D.draw_goal(1, 0)
    again = D.draw_goal(1, 0)
    assert g["start"].tolist() == again["start"].tolist() and g["goal"].tolist() == again["goal"].tolist()
    assert D.draw_goal(1, 1)["start"].tolist() != g["start"].tolist()
    assert 0 <= g["offset"] <= D.GOAL_TRAJ_LENGTH - 25
    # the goal is reachable: the trajectory's own 25 actions lead there from the start
    rng = np.random.default_rng([1, 0, D._GOAL_KEY])
    states, actions = D.simulate(rng, np.ones(1, bool), D.GOAL_TRAJ_LENGTH)
    assert states[0, g["offset"]].tolist() == g["start"].astype(np.float32).tolist()
    replay = P.rollout_batch(g["start"][None], actions[:, g["offset"] : g["offset"] + 25].astype(np.float64))
    assert replay[0, -1].tolist() == g["goal"].astype(np.float32).tolist()
    np.testing.assert_array_equal(g["actions"], actions[0, g["offset"] : g["offset"] + 25])
    P.check_states(np.stack([g["start"], g["goal"]]))


def test_cli_data_pusht(tmp_path):
    out = tmp_path / "p.safetensors"
    r = CliRunner().invoke(app, ["data", "pusht", "-n", "4", "-T", "6", "--img-size", "16", "--workers", "1", "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "episodes that move the block:" in r.output and out.is_file()
    assert D.load_dataset(out).n_episodes == 4
    bad = CliRunner().invoke(app, ["data", "pusht", "--scripted-share", "1.5"])
    assert bad.exit_code != 0
    burst = tmp_path / "b.safetensors"
    r = CliRunner().invoke(app, ["data", "pusht", "-n", "4", "-T", "6", "--img-size", "16", "--workers", "1",
                                 "--burst-share", "0.5", "-o", str(burst)])
    assert r.exit_code == 0, r.output
    assert D.load_dataset(burst).meta["burst_share"] == "0.5"


def test_cli_env_render_pusht(tmp_path):
    acts = tmp_path / "a.json"
    acts.write_text("[[0, -0.3], [0, -0.3], [0.05, -0.3]]")
    out = tmp_path / "p.png"
    args = ["env", "render", "--env", "pusht", "--start", "250,440,250,300,0", "--goal", "250,300,250,200,0"]
    r = CliRunner().invoke(app, [*args, "--actions", str(acts), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and "after 3 actions" in r.output
    # the printed final state is the module's rollout
    want = P.rollout_batch(np.array([[250, 440, 250, 300, 0, 0, 0.0]]), np.array([[[0, -0.3], [0, -0.3], [0.05, -0.3]]]))[0, -1]
    assert f"({want[0]:.2f}, {want[1]:.2f}, {want[2]:.2f}, {want[3]:.2f}" in r.output
    for bad, msg in ((["--start", "1,2"], "5 or 7 numbers"), (["--start", "250,440,2,300,0"], "outside the walls"),
                     (["--layout", "32,30"], "no layout")):
        r = CliRunner().invoke(app, [*args, *bad, "--out", str(tmp_path / "x.png")])
        assert r.exit_code == 1 and msg in r.output, r.output
