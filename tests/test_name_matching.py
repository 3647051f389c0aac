"""One rule for naming a stored variant or model by its hash: a prefix of at least 6 characters, everywhere."""

from __future__ import annotations

import pytest

from mbq.db import open_registry
from mbq.errors import MbqError, UnknownNameError
from mbq.records import MIN_HASH_PREFIX, VariantInfo, is_hash_prefix, match_name
from mbq.stats.units import VariantIndex

VHASH = "abcdef0123" + "4" * 54
MHASH = "a1b2c3d4e5" + "6" * 54


@pytest.fixture
def reg(tmp_path):
    reg = open_registry(tmp_path / "r.db")
    mid = reg.upsert_model("tiny", MHASH)
    bid = reg.upsert_budget("bA", {"goal_H": 9})
    reg.add_goals("wall", "wall", {"W": 32, "D": 30}, "t",
                  [dict(seed=1, episode=0, start_x=10.0, start_y=20.0, goal_x=50.0, goal_y=20.0, init_dist=40.0)])
    vid = reg.upsert_variant(VHASH, "uniform_int4", family="uniform")
    reg.set_variant_size(vid, mid, size_mib=0.5)
    run = reg.get_or_create_run(mid, vid, bid, reg.goal_set("wall").id, 1, 1)
    reg.claim_run(run, 60)
    reg.record_episode(run, reg.goals("wall")[0].id, 0, success=True, init_dist=40.0, final_dist=1.0)
    reg.finish_run(run)
    return reg


def test_the_rule():
    assert MIN_HASH_PREFIX == 6
    assert not is_hash_prefix("a", VHASH) and not is_hash_prefix("abcde", VHASH)
    assert is_hash_prefix("abcdef", VHASH) and is_hash_prefix("ABCDEF", VHASH) and not is_hash_prefix("abcdf0", VHASH)
    items = [("x", "abcdef11"), ("abcdef", "99999999")]
    # a name wins over a hash prefix that happens to spell it
    assert match_name("abcdef", items, lambda i: (i[0],), lambda i: i[1]) == [("abcdef", "99999999")]


@pytest.mark.parametrize("ref", ["a", "ab", "abcde"])
def test_a_short_prefix_is_refused_everywhere(reg, ref):
    """Every lookup of a variant or a model by hash refuses a prefix under 6 characters."""
    with pytest.raises(UnknownNameError):
        reg.find_variant(ref)
    assert reg.run_summaries(variant=ref) == []
    with pytest.raises(MbqError):
        reg.find_run(f"{ref}/bA/1")
    with pytest.raises(UnknownNameError):
        reg.episode_records(variants=[ref])
    with pytest.raises(UnknownNameError):
        reg.run_records(variants=[ref])
    with pytest.raises(UnknownNameError):
        reg.episode_records(model=ref)  # models: the same rule
    assert reg.episode_details(variant=ref) == [] and reg.episode_details(model=ref) == []
    assert reg.variant_infos(model=ref)[0].size_mib is None
    index = VariantIndex.build([VariantInfo(name="uniform_int4", content_hash=VHASH, family="uniform")])
    assert index.get(ref) is None


def test_a_six_character_prefix_names_it_everywhere(reg):
    ref, mref = VHASH[:6], MHASH[:6]
    assert reg.find_variant(ref).name == "uniform_int4"
    assert [r.variant for r in reg.run_summaries(variant=ref)] == ["uniform_int4"]
    assert reg.find_run(f"{ref}/bA/1").variant == "uniform_int4"
    assert len(reg.episode_records(variants=[ref])) == 1 and len(reg.run_records(variants=[ref])) == 1
    assert len(reg.episode_records(model=mref)) == 1
    assert len(reg.episode_details(variant=ref)) == 1 and len(reg.episode_details(model=mref)) == 1
    assert reg.variant_infos(model=mref)[0].size_mib == 0.5
    index = VariantIndex.build([VariantInfo(name="uniform_int4", content_hash=VHASH, family="uniform")])
    assert index.get(ref).name == "uniform_int4"


def test_records_leaving_the_registry_are_frozen_plain_records(reg):
    import dataclasses

    from sqlmodel import SQLModel

    summary = reg.run_summaries()[0]
    (episode, _), = reg.episode_rows(summary.run.id)
    things = [reg.run(summary.run.id), reg.goal_set("wall"), *reg.goals("wall"), reg.find_variant("uniform_int4"),
              summary, summary.run, episode, *reg.episode_details(),
              reg.run_of_cell(summary.run.model_id, summary.run.variant_id, summary.run.budget_id,
                              summary.run.goal_set_id, 1)]
    for thing in things:
        assert dataclasses.is_dataclass(thing) and not isinstance(thing, SQLModel), type(thing)
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(thing, "id" if hasattr(thing, "id") else "variant", 0)
    assert reg.goals("wall")[0].layout == {"W": 32, "D": 30}  # parsed, never JSON text


def test_run_signals_are_aggregated_by_mbq_stats():
    from mbq.stats.signals import RUN_SIGNALS, batch_norm, batch_signals, mean_signals

    assert batch_norm([3.0, 4.0]) == 5.0 and batch_norm([]) is None
    assert batch_signals({"div_visual_emb": [3.0, 4.0], "visual_dist": [1.0]}) == {"batch_div_visual_emb": 5.0}
    assert mean_signals({"div_visual_emb": [3.0, 4.0], "empty": []}) == {"div_visual_emb": 3.5}
    assert RUN_SIGNALS == ("batch_div_visual_emb", "batch_div_proprio_emb")


def test_the_registry_reads_run_signals_from_stats_without_scipy():
    import subprocess
    import sys

    code = ("import sys, mbq.db, mbq.stats.signals; "
            "print([m for m in ('scipy', 'mbq.stats.intervals', 'matplotlib', 'torch') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"
