"""The record API others read through: episode/run records, variant infos, imports, provenance."""

from __future__ import annotations

import pytest

from mbq.db import open_registry
from mbq.errors import RegistryError, UnknownNameError
from mbq.records import EpisodeRecord, RunRecord, VariantInfo


def _goal(seed, episode):
    return dict(seed=seed, episode=episode, start_x=10.0, start_y=20.0, goal_x=50.0, goal_y=20.0, init_dist=40.0 + episode)


@pytest.fixture
def reg(tmp_path):
    reg = open_registry(tmp_path / "r.db")
    mid = reg.upsert_model("tiny", "a" * 64)
    bid = reg.upsert_budget("bA", {"goal_H": 9})
    reg.add_goals("wall", "wall", {"W": 32, "D": 30}, "t", [_goal(s, e) for s in (1, 2) for e in range(2)])
    gs = reg.goal_set("wall").id
    goal_ids = {(g.seed, g.episode): g.id for g in reg.goals("wall")}
    for name, h, fam, outcomes in (("fp32", "f" * 64, "full", (1, 1)), ("uniform_int4", "u" * 64, "uniform", (1, 0))):
        vid = reg.upsert_variant(h, name, family=fam)
        reg.set_variant_size(vid, mid, size_mib=2.0 if fam == "full" else 0.5, groups={"encoder": 0.1}, disk_bytes=1000)
        for seed in (1, 2):
            run = reg.get_or_create_run(mid, vid, bid, gs, seed, 2)
            reg.claim_run(run, 60)
            for e, ok in enumerate(outcomes):
                reg.record_episode(
                    run, goal_ids[(seed, e)], e, success=bool(ok), init_dist=40.0 + e, final_dist=1.0 if ok else 20.0,
                    signals={"div_visual_emb": 3.0, "div_proprio_emb": 4.0},
                )
            reg.finish_run(run)
    return reg


def test_episode_records_carry_the_paired_unit(reg):
    recs = reg.episode_records()
    assert len(recs) == 8
    r = [x for x in recs if x.variant == "uniform_int4" and x.seed == 2 and x.episode == 1][0]
    assert (r.budget, r.success, r.init_dist, r.final_dist, r.source) == ("bA", False, 41.0, 20.0, "mbq")
    assert r.variant_hash == "u" * 64 and r.signals == {"div_visual_emb": 3.0, "div_proprio_emb": 4.0}
    assert len(reg.episode_records(variants=["fp32"])) == 4
    assert reg.episode_records(budget="bB") == []
    with pytest.raises(UnknownNameError):
        reg.episode_records(variants=["nope"])


def test_run_records_summarise_and_carry_batch_signals(reg):
    runs = reg.run_records(variants=["uniform_int4"])
    assert [(r.seed, r.n_episodes, r.success_rate, r.mean_final_dist, r.size_mib) for r in runs] == [
        (1, 2, 0.5, 10.5, 0.5),
        (2, 2, 0.5, 10.5, 0.5),
    ]
    sig = runs[0].signals
    assert sig["div_visual_emb"] == 3.0
    assert sig["batch_div_visual_emb"] == pytest.approx(3.0 * 2**0.5)  # Frobenius norm over 2 episodes
    assert sig["batch_div_proprio_emb"] == pytest.approx(4.0 * 2**0.5)


def test_variant_infos_with_sizes(reg):
    infos = {v.name: v for v in reg.variant_infos()}
    assert infos["fp32"].size_mib == 2.0 and infos["uniform_int4"].disk_bytes == 1000
    assert infos["uniform_int4"].family == "uniform"


def _ext():
    v = VariantInfo(name="uniform_int4", content_hash="u" * 64, family="uniform", size_mib=68.12, aliases=("encfp16_0",))
    eps = [
        EpisodeRecord("uniform_int4", "u" * 64, "bA", 1, 0, True, 30.0, signals={"visual_dist": 5.0}),
        EpisodeRecord("encfp16_0", "u" * 64, "bA", 1, 0, False, 30.0),  # the same unit under an alias
        EpisodeRecord("uniform_int4", "u" * 64, "bA", 1, 1, False, 31.0),
    ]
    runs = [RunRecord("uniform_int4", "u" * 64, "bA", 1, 2, 0.5, size_mib=68.12, signals={"div_visual_emb": 9.0})]
    return eps, runs, [v]


def test_import_external_keeps_first_of_duplicate_units_and_is_idempotent(reg):
    eps, runs, vs = _ext()
    summary = reg.import_external("orig.csv", eps, runs, vs, file_hash="x1")
    assert (summary.episodes, summary.runs, summary.duplicates_dropped) == (2, 1, 1)
    got = reg.episode_records(source="import:orig.csv")
    assert [(r.episode, r.success, r.source) for r in got] == [(0, True, "import:orig.csv"), (1, False, "import:orig.csv")]
    assert reg.import_external("orig.csv", eps, runs, vs, file_hash="x1").already_imported
    assert len(reg.episode_records(source="orig.csv")) == 2
    assert len(reg.episode_records(source="mbq")) == 8
    assert len(reg.episode_records()) == 10
    (run,) = reg.run_records(source="orig.csv")
    assert run.size_mib == 68.12 and run.signals == {"div_visual_emb": 9.0}
    # the imported configuration is mbq's uniform_int4 (same content hash): one variant row
    assert [v.name for v in reg.variant_infos()] == ["fp32", "uniform_int4"]
    assert "encfp16_0" in reg.find_variant("encfp16_0").aliases
    assert reg.variant_infos(source="orig.csv")[1].size_mib == 68.12


def test_import_external_other_content_needs_replace(reg):
    eps, runs, vs = _ext()
    reg.import_external("orig.csv", eps, runs, vs, file_hash="x1")
    with pytest.raises(RegistryError, match="other content"):
        reg.import_external("orig.csv", eps[:1], [], vs, file_hash="x2")
    s = reg.import_external("orig.csv", eps[:1], [], vs, file_hash="x2", replace=True)
    assert s.replaced and s.episodes == 1
    assert len(reg.episode_records(source="orig.csv")) == 1
    assert reg.run_records(source="orig.csv") == []


def test_import_of_an_unknown_variant_is_refused_and_stores_nothing(reg):
    eps = [EpisodeRecord("weird", "w" * 64, "bA", 1, 0, True, 30.0)]
    with pytest.raises(RegistryError, match="weird"):
        reg.import_external("bad.csv", eps, [], [])
    assert reg.sources() == ["mbq"]


def test_provenance(reg):
    p = reg.provenance()
    assert p["models"][0]["weight_hash"] == "a" * 64
    assert p["budgets"] == {"bA": {"goal_H": 9}}
    assert p["goal_sets"][0]["seeds"] == [1, 2] and p["goal_sets"][0]["n_goals"] == 4
    assert (p["runs"], p["runs_done"], p["episodes"]) == (4, 4, 8)
    assert p["last_episode_at"] >= p["first_episode_at"]


def test_executed_actions_of_any_width_read_back_in_their_own_shape(tmp_path):
    import numpy as np

    from mbq.db import pack_actions, unpack_actions

    two = np.arange(10, dtype=float).reshape(5, 2) / 3
    assert pack_actions(two) == np.ascontiguousarray(two, dtype="<f8").tobytes()  # width 2: as every release stored it
    three = np.arange(12, dtype=float).reshape(4, 3) - 5.5
    for a in (two, three, np.zeros((0, 3))):
        back = unpack_actions(pack_actions(a))
        assert back.shape == a.shape and np.array_equal(back, a)
    reg = open_registry(tmp_path / "w.db")
    mid = reg.upsert_model("m", "a" * 64)
    bid = reg.upsert_budget("b", {"goal_H": 2})
    reg.add_goals("g", "wall", {"W": 32, "D": 30}, "t", [_goal(1, 0)])
    vid = reg.upsert_variant("f" * 64, "fp32", family="full")
    run = reg.get_or_create_run(mid, vid, bid, reg.goal_set("g").id, 1, 1)
    reg.claim_run(run, 60)
    reg.record_episode(run, reg.goals("g")[0].id, 0, success=True, init_dist=1.0, final_dist=0.5, actions=three)
    (ep, _sig), = reg.episode_rows(run)
    assert ep.executed_actions().shape == (4, 3) and np.array_equal(ep.executed_actions(), three)
    reg.close()
