"""A study's stored episodes are identical whatever executes it: serially, 2 local workers, a Dask cluster."""

from __future__ import annotations

import pytest

from mbq.db import open_registry
from mbq.errors import ConfigError
from mbq.study import load_study
from mbq.study.executors import DaskExecutor, LocalExecutor, SerialExecutor, default_workers, make_executor
from mbq.study.runner import resolve_study, run_study
from helpers.study_tiny import N_CELLS, N_EPISODES, make_tiny_study, stored_episodes


def _run(folder, executor):
    study = make_tiny_study(folder)
    db = folder / "mbq.db"
    with open_registry(db) as reg:
        rs = resolve_study(load_study(study), reg)
        out = run_study(reg, rs, folder / "out", executor=executor, analyse=False)
    assert out.cells_planned == N_CELLS and out.episodes_planned == N_EPISODES
    return stored_episodes(db), out


def test_serial_two_workers_and_dask_store_identical_episodes(tmp_path):
    distributed = pytest.importorskip("distributed")
    serial, out = _run(tmp_path / "serial", SerialExecutor())
    assert len(serial) == N_EPISODES
    # the comparison is not vacuous: episodes differ from one another, variants from one another
    assert len(set(serial.values())) == N_EPISODES
    assert {t.worker for t in out.timings} == {out.timings[0].worker}

    workers, out2 = _run(tmp_path / "workers", LocalExecutor(2, threads=1))
    assert len({t.worker for t in out2.timings}) == 2  # both worker processes planned cells
    assert workers == serial

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        ex = DaskExecutor(cluster.scheduler_address)
        try:
            ex.connect()
            assert ex.n_workers == 2
            dask, out3 = _run(tmp_path / "dask", ex)
        finally:
            ex.close()
    assert dask == serial
    assert {t.worker for t in out3.timings}.isdisjoint({t.worker for t in out.timings + out2.timings})


def test_make_executor_choices_and_errors(monkeypatch):
    assert isinstance(make_executor("local", workers=1), SerialExecutor)
    ex = make_executor("local", workers=3)
    assert isinstance(ex, LocalExecutor) and ex.n_workers == 3 and ex.threads == 1
    auto = make_executor("local")  # one single-threaded worker per core
    assert (auto.n_workers, auto.name) == (default_workers(), "local" if default_workers() > 1 else "serial")
    with pytest.raises(ConfigError, match="unknown executor"):
        make_executor("slurm")
    with pytest.raises(ConfigError, match="--scheduler"):
        make_executor("dask", scheduler=None)
    # without dask.distributed installed: one line naming the install command
    monkeypatch.setitem(__import__("sys").modules, "distributed", None)
    with pytest.raises(ConfigError, match=r"pip install 'mbq\[dask\]'"):
        make_executor("dask", scheduler="tcp://127.0.0.1:8786")


def test_unreachable_scheduler_is_one_clear_error():
    pytest.importorskip("distributed")
    ex = DaskExecutor("tcp://127.0.0.1:9", timeout_s=1.0)
    with pytest.raises(ConfigError, match="cannot reach the Dask scheduler"):
        ex.connect()


def test_the_model_cache_keeps_two_checkpoints_with_the_same_weights_but_another_config_apart(tmp_path):
    import dataclasses

    from mbq.model import build_model, save_checkpoint, weight_hash
    from mbq.model.config import get_preset
    from mbq.plan import get_budget
    from mbq.quant import resolve_variant
    from mbq.study.executors import WorkUnit, _unit_model

    cfg = get_preset("tiny")
    other = dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, ln_eps=1e-3))
    a, b = build_model(cfg, seed=1), build_model(other, seed=1)
    whash = weight_hash(a.state_dict())
    assert weight_hash(b.state_dict()) == whash  # ln_eps is config only: the same weights
    variant = resolve_variant("uniform_int4", a).to_json()
    budget = get_budget("bA").to_dict()
    models = {}
    for name, m in (("a", a), ("b", b)):
        unit = WorkUnit(0, name, str(save_checkpoint(m, tmp_path / name)), whash, variant, budget, ())
        models[name] = _unit_model(unit)[0]
    assert models["a"].config.encoder.ln_eps == cfg.encoder.ln_eps
    assert models["b"].config.encoder.ln_eps == 1e-3  # its own, not the first folder's cached variant
