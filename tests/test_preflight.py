"""One validation pass before any write (issue 34), shared by `mbq plan`, `mbq study run` and `mbq study
show`: model vs budget (frameskip), model vs world, goal set vs world. Each bad input is one `error:` line,
exit 1, and the registry file is byte-identical afterwards; a user budget without frameskip takes the
model's (an imported DINO-WM checkpoint with frameskip 2 plans), and no existing budget hash changes."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from helpers.dinowm_testdata import Tiny, hydra_text, make_run
from helpers.fault_common import copy_registry, file_digest
from mbq.cli import app

runner = CliRunner()
TINY_NO_FS = "[budgets.tiny2]\ngoal_H = 2\nopt_steps = 1\nmax_iter = 1\nsamples = 8\ntopk = 2\n"


@pytest.fixture(scope="module")
def fs2(tmp_path_factory):
    """A registry holding an imported DINO-WM checkpoint with frameskip 2 (named fs2) and one Wall run of
    mbq's tiny model, so the registry has goals, a budget and a run to keep unchanged."""
    root = tmp_path_factory.mktemp("fs2")
    s = Tiny(num_hist=1)
    run = make_run(root, s, seed=2, with_decoder=False,
                   hydra_override=hydra_text(s).replace("has_decoder: true", "has_decoder: false"))
    stats = root / "stats.json"
    stats.write_text(json.dumps(run.stats))
    db = root / "mbq.db"
    env = {"MBQ_DB": str(db), "MBQ_HOME": str(root / "home")}
    r = runner.invoke(app, ["import", "dinowm", str(run.run_dir), "--dinov2", str(run.dinov2), "--stats", str(stats),
                            "--name", "fs2"], env=env)
    assert r.exit_code == 0, r.output
    from mbq.model import build_model, save_checkpoint

    save_checkpoint(build_model("tiny", seed=1), root / "tiny-model")
    (root / "b.toml").write_text(TINY_NO_FS)
    r = runner.invoke(app, ["plan", "--model", str(root / "tiny-model"), "--budget", "tiny2", "--budgets",
                            str(root / "b.toml"), "--variant", "fp32", "--seed", "1", "-n", "1"], env=env)
    assert r.exit_code == 0, r.output
    return root


@pytest.fixture
def reg(fs2, tmp_path, monkeypatch):
    db = copy_registry(fs2 / "mbq.db", tmp_path / "mbq.db")
    monkeypatch.setenv("MBQ_DB", str(db))
    monkeypatch.setenv("MBQ_HOME", str(fs2 / "home"))
    return db


def _study(tmp_path, model: str, budget: str = "bA", env: str = "wall", goal_set: str = "wall", extra: str = "") -> str:
    text = (f'[study]\nname = "s"\ndescription = "t"\nmodel = "{model}"\nepisodes = 1\nenv = "{env}"\n'
            f'goal_set = "{goal_set}"\n{extra}\n[[stage]]\nname = "a"\nbudgets = ["{budget}"]\nseeds = [1]\n'
            'variants = ["fp32"]\n')
    path = tmp_path / "s.toml"
    path.write_text(text)
    return str(path)


def _refused(reg, args, needle: str) -> None:
    before = file_digest(reg)
    r = runner.invoke(app, args)
    assert r.exit_code == 1, r.output
    assert isinstance(r.exception, SystemExit) and "Traceback" not in r.output
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and needle in errors[0], r.output
    assert r.output.strip().splitlines()[-1].startswith("error:") or len(r.output.strip().splitlines()) == 1
    assert file_digest(reg) == before, "the registry file changed"
    assert not (reg.parent / (reg.name + "-wal")).exists() or (reg.parent / (reg.name + "-wal")).stat().st_size == 0


def test_plan_refuses_a_budget_of_another_frameskip_before_any_write(reg):
    _refused(reg, ["plan", "--model", "fs2", "--budget", "bA", "--variant", "fp32", "--seed", "1", "-n", "1"],
             "frameskip")


def test_study_show_and_run_refuse_the_frameskip_mismatch(reg, tmp_path):
    study = _study(tmp_path, "fs2")
    _refused(reg, ["study", "show", study], "frameskip")
    _refused(reg, ["study", "run", study], "frameskip")


def test_study_refuses_a_goal_set_of_another_world(reg, tmp_path):
    study = _study(tmp_path, "default", budget="pusht_study", env="pusht", goal_set="wall")
    _refused(reg, ["study", "show", study], "holds wall goals")
    _refused(reg, ["study", "run", study], "holds wall goals")


def test_study_refuses_a_model_of_another_world(reg, tmp_path):
    study = _study(tmp_path, "default", budget="pusht_study", env="pusht", goal_set="pusht")
    _refused(reg, ["study", "run", study], "plan pusht goals with a model trained on pusht")


def test_a_user_budget_without_frameskip_takes_the_models(reg, fs2):
    from mbq.db import open_registry

    r = runner.invoke(app, ["plan", "--model", "fs2", "--budget", "fs_free", "--budgets", str(_free(fs2)),
                            "--variant", "fp32", "--seed", "1", "-n", "1"])
    assert r.exit_code == 0, r.output
    with open_registry(reg, readonly=True) as rg:
        stored = {s.budget: s for s in rg.run_summaries()}
        assert rg.provenance()["budgets"]["fs_free"]["frameskip"] == 2
    assert stored["fs_free"].run.state == "done"


def _free(root):
    path = root / "free.toml"
    path.write_text("[budgets.fs_free]\ngoal_H = 2\nopt_steps = 1\nmax_iter = 1\nsamples = 8\ntopk = 2\n")
    return path


def test_budget_hashes_do_not_change():
    from mbq.plan import get_budget, parse_budgets
    from mbq.plan.budgets import Budget
    from mbq.preflight import budget_for_model

    omitted = parse_budgets(TINY_NO_FS)["tiny2"]
    explicit = parse_budgets(TINY_NO_FS + "frameskip = 5\n")["tiny2"]
    assert omitted.content_hash == explicit.content_hash and omitted == explicit
    assert omitted.settings() == explicit.settings() and "frameskip_from_model" not in omitted.to_dict()
    five = type("M", (), {"frameskip": 5})()
    two = type("M", (), {"frameskip": 2})()
    assert budget_for_model(omitted, five).content_hash == omitted.content_hash
    assert budget_for_model(omitted, two).frameskip == 2
    # a budget that sets frameskip, and a shipped one, keep theirs
    assert budget_for_model(explicit, two).frameskip == 5
    assert budget_for_model(get_budget("bA"), two).frameskip == 5
    assert get_budget("bA").content_hash == Budget("bA", goal_H=9, opt_steps=2, max_iter=2, success_at="iteration_end",
                                                   oracle_stop="batch").content_hash
    with pytest.raises(Exception, match="unknown key"):
        parse_budgets(TINY_NO_FS + "frameskip_from_model = true\n")


def test_a_variant_the_model_cannot_take_is_refused_before_any_write(reg, fs2, tmp_path):
    bits = tmp_path / "late.toml"
    bits.write_text('default = 4\n[bits]\n"encoder.blocks.1[01].*" = 32\n')  # blocks 10, 11: the tiny model has 2
    _refused(reg, ["plan", "--model", str(fs2 / "tiny-model"), "--budget", "tiny2", "--budgets", str(fs2 / "b.toml"),
                   "--variant", str(bits), "--seed", "1", "-n", "1"], "matches no quantizable layer")

