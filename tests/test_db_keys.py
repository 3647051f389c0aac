"""Natural keys: the same episode, run, goal or configuration can never be stored twice."""

from __future__ import annotations

import json
import math
import sqlite3

import pytest

from mbq.db import DuplicateError, open_registry
from mbq.errors import IntegrityError, RegistryError, UnknownNameError


def _goal(seed, episode):
    return dict(seed=seed, episode=episode, start_x=10.0, start_y=20.0, goal_x=50.0, goal_y=20.0, init_dist=40.0)


@pytest.fixture
def cell(tmp_path):
    reg = open_registry(tmp_path / "r.db")
    mid = reg.upsert_model("tiny", "a" * 64)
    vid = reg.upsert_variant("v" * 64, "uniform_int4", family="uniform")
    bid = reg.upsert_budget("tiny", {"goal_H": 2})
    reg.add_goals("wall", "wall", {"W": 32, "D": 30}, "test", [_goal(1, e) for e in range(3)])
    gs = reg.goal_set("wall")
    run = reg.get_or_create_run(mid, vid, bid, gs.id, 1, 3)
    return reg, run, {g.episode: g.id for g in reg.goals("wall")}


def test_inserting_an_episode_twice_fails_cleanly_and_changes_nothing(cell):
    reg, run, goals = cell
    reg.record_episode(run, goals[0], 0, success=True, init_dist=40.0, final_dist=1.0, signals={"div_visual_emb": 2.0})
    with pytest.raises(DuplicateError, match="already stored"):
        reg.record_episode(run, goals[0], 0, success=False, init_dist=40.0, final_dist=9.0, signals={"div_visual_emb": 7.0})
    (ep,) = reg.episode_records()
    assert ep.success is True and ep.final_dist == 1.0 and ep.signals == {"div_visual_emb": 2.0}


def test_duplicate_error_is_a_registry_error(cell):
    reg, run, goals = cell
    reg.record_episode(run, goals[1], 1, success=True, init_dist=40.0)
    with pytest.raises(RegistryError):
        reg.record_episode(run, goals[1], 1, success=True, init_dist=40.0)


def test_episode_needs_an_existing_goal_and_run(cell):
    reg, run, _ = cell
    with pytest.raises(RegistryError, match="refused"):
        reg.record_episode(run, 999, 0, success=True, init_dist=1.0)
    with pytest.raises(RegistryError, match="refused"):
        reg.record_episode(run + 100, 1, 0, success=True, init_dist=1.0)


def test_non_finite_signals_are_not_stored(cell):
    reg, run, goals = cell
    reg.record_episode(
        run, goals[0], 0, success=False, init_dist=40.0, final_dist=math.nan, signals={"a": math.nan, "b": 1.5, "c": math.inf}
    )
    (ep,) = reg.episode_records()
    assert ep.final_dist is None and ep.signals == {"b": 1.5}


def test_one_cell_is_one_run(cell):
    reg, run, _ = cell
    r = reg.run(run)
    again = reg.get_or_create_run(r.model_id, r.variant_id, r.budget_id, r.goal_set_id, 1, 2)
    assert again == run and reg.run(run).n_episodes == 3  # never lowers the target
    more = reg.get_or_create_run(r.model_id, r.variant_id, r.budget_id, r.goal_set_id, 1, 5)
    assert more == run and reg.run(run).n_episodes == 5
    assert len(reg.run_summaries()) == 1


def test_aliases_share_one_variant_row(tmp_path):
    reg = open_registry(tmp_path / "r.db")
    a = reg.upsert_variant("h" * 64, "uniform_int4", family="uniform")
    b = reg.upsert_variant("h" * 64, "ret0_tail", family="retention")
    c = reg.upsert_variant("h" * 64, "encfp16_0")
    assert a == b == c
    (info,) = reg.variant_infos()
    assert info.name == "uniform_int4" and info.family == "uniform"
    assert set(info.aliases) == {"ret0_tail", "encfp16_0"}
    assert reg.find_variant("encfp16_0").id == a
    assert reg.find_variant("hhhhhhhh").id == a
    with pytest.raises(UnknownNameError, match="uniform_int4"):
        reg.find_variant("mixed_int4")


def test_a_budget_name_means_one_setting(tmp_path):
    reg = open_registry(tmp_path / "r.db")
    a = reg.upsert_budget("bA", {"goal_H": 9})
    assert reg.upsert_budget("bA", {"goal_H": 9}) == a
    with pytest.raises(RegistryError, match="other settings"):
        reg.upsert_budget("bA", {"goal_H": 10})
    with pytest.raises(RegistryError, match="same settings"):
        reg.upsert_budget("bA_copy", {"goal_H": 9})


def test_goals_are_never_overwritten(tmp_path):
    reg = open_registry(tmp_path / "r.db")
    assert reg.add_goals("wall", "wall", {"W": 32, "D": 30}, "t", [_goal(1, 0), _goal(1, 1)]) == (2, 0)
    changed = dict(_goal(1, 1), start_x=99.0)
    assert reg.add_goals("wall", "wall", {"W": 32, "D": 30}, "t", [changed, _goal(1, 2)]) == (1, 1)
    assert [g.start_x for g in reg.goals("wall")] == [10.0, 10.0, 10.0]
    with pytest.raises(RegistryError, match="another --name"):
        reg.add_goals("wall", "wall", {"W": 20, "D": 30}, "t", [_goal(2, 0)])


def test_the_same_weights_with_another_config_are_refused_and_nothing_changes(tmp_path):
    reg = open_registry(tmp_path / "r.db")
    cfg = {"name": "tiny", "task": "wall", "frameskip": 5, "encoder": {"dim": 48, "depth": 2}}
    mid = reg.upsert_model("tiny", "a" * 64, config=cfg)
    # the same config again, under another preset name, naming a setting the stored one lacks, or
    # none at all: the same model
    assert reg.upsert_model("tiny", "a" * 64, config=dict(cfg)) == mid
    assert reg.upsert_model("tiny", "a" * 64, config={**cfg, "name": "renamed"}) == mid
    assert reg.upsert_model("tiny", "a" * 64, config={**cfg, "added_later": 1}) == mid
    assert reg.upsert_model("other-name", "a" * 64) == mid
    for other, named in (({**cfg, "frameskip": 3}, "frameskip"), ({**cfg, "encoder": {"dim": 48, "depth": 3}}, "encoder.depth")):
        with pytest.raises(IntegrityError, match=rf"another config \({named} differ\)"):
            reg.upsert_model("copy", "a" * 64, config=other)
    with sqlite3.connect(tmp_path / "r.db") as con:
        ((name, stored),) = con.execute("SELECT name, config_json FROM models").fetchall()
    assert name == "tiny" and json.loads(stored) == cfg
