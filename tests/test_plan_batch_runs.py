"""oracle_stop = "batch" through the registry: a run is one oracle batch, planned whole, with a fixed size."""

from __future__ import annotations

import pytest
import sqlalchemy as sa

from mbq.db import open_registry
from mbq.registry.tables import EpisodeRow  # the test deletes stored episodes itself
from mbq.errors import InputError
from mbq.execute import batch_chunks, plan_cells
from mbq.plan import Budget

BATCH = Budget("tinyb", goal_H=2, opt_steps=3, max_iter=1, samples=16, topk=4, oracle_stop="batch")


@pytest.fixture
def tiny(tmp_path):
    from mbq.model import build_model, save_checkpoint

    return str(save_checkpoint(build_model("tiny"), tmp_path / "tiny-model"))


def _outcomes(reg):
    return {(r.seed, r.episode): (r.success, r.final_dist) for r in reg.episode_records()}


def _spy(monkeypatch):
    import mbq.plan

    calls, real = [], mbq.plan.plan_episodes

    def spy(model, specs, budget, **kw):
        calls.append((len(specs), list(kw.get("batches") or [])))
        return real(model, specs, budget, **kw)

    monkeypatch.setattr(mbq.plan, "plan_episodes", spy)
    return calls


def test_a_batch_run_is_planned_whole_whatever_the_chunk_size_and_on_resume(tiny, tmp_path, monkeypatch):
    calls = _spy(monkeypatch)
    a = open_registry(tmp_path / "a.db")
    plan_cells(a, model_ref=tiny, variants=["fp32"], budget=BATCH, seeds=[1, 2], n_episodes=3)
    want = _outcomes(a)
    assert len(want) == 6
    # planner calls of one episode each would split the runs: under batch they are not split
    b = open_registry(tmp_path / "b.db")
    calls.clear()
    plan_cells(b, model_ref=tiny, variants=["fp32"], budget=BATCH, seeds=[1, 2], n_episodes=3, max_batch=1)
    assert _outcomes(b) == want
    assert [(n, len(set(lab))) for n, lab in calls] == [(3, 1), (3, 1)]  # one call per run, one batch label
    # a run missing one episode replans its whole batch and stores only the missing one
    with b.session() as s:
        ids = [e.id for e in s.exec(sa.select(EpisodeRow).where(EpisodeRow.episode == 1)).scalars()]
        for i in ids:
            s.exec(sa.text("DELETE FROM episode_signals WHERE episode_id = :i"), params={"i": i})
        s.exec(sa.delete(EpisodeRow).where(EpisodeRow.episode == 1))
    calls.clear()
    out = plan_cells(b, model_ref=tiny, variants=["fp32"], budget=BATCH, seeds=[1, 2], n_episodes=3)
    assert out.planned == 2 and _outcomes(b) == want
    assert [(n, len(set(lab))) for n, lab in calls] == [(6, 2)]  # both runs whole, as two batches


def test_batch_chunks_keep_runs_together_only_under_batch():
    from mbq.execute import EpisodeTask

    tasks = [EpisodeTask(run_id=r, goal_id=0, seed=1, episode=e, task="wall", start=(10.0, 10.0), goal=(50.0, 50.0),
                         params_json="{\"D\":30,\"W\":32}", noise_seed=e) for r, n in ((1, 3), (2, 2), (3, 4)) for e in range(n)]
    runs = [[t.run_id for t in c] for c in batch_chunks(tasks, BATCH, max_batch=5)]
    assert runs == [[1, 1, 1, 2, 2], [3, 3, 3, 3]]
    assert [len(c) for c in batch_chunks(tasks, Budget("n", goal_H=1, opt_steps=1, max_iter=1), max_batch=5)] == [5, 4]


def test_a_batch_runs_episode_count_is_fixed_once_stored(tiny, tmp_path):
    reg = open_registry(tmp_path / "c.db")
    plan_cells(reg, model_ref=tiny, variants=["fp32"], budget=BATCH, seeds=[1], n_episodes=2)
    with pytest.raises(InputError, match="one oracle batch.*batch of 2; asking for 3"):
        plan_cells(reg, model_ref=tiny, variants=["fp32"], budget=BATCH, seeds=[1], n_episodes=3)
    assert reg.run_summaries()[0].run.n_episodes == 2  # nothing was raised
    plan_cells(reg, model_ref=tiny, variants=["fp32"], budget=BATCH, seeds=[1], n_episodes=2)  # the same batch: fine
    # without the batch oracle a run grows as before
    free = Budget("tinyn", goal_H=2, opt_steps=3, max_iter=1, samples=16, topk=4)
    plan_cells(reg, model_ref=tiny, variants=["fp32"], budget=free, seeds=[1], n_episodes=2)
    plan_cells(reg, model_ref=tiny, variants=["fp32"], budget=free, seeds=[1], n_episodes=3)
    assert len([r for r in reg.episode_records() if r.budget == "tinyn"]) == 3
