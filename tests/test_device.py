"""One device rule for every command that runs a model (issue 32): resolution, refusal, the CPU path
unchanged under `auto`, no tensor made without an explicit device, memory-bounded planning, workers
that own a device, and reduced precision as its own variant."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from mbq.device import parse_memory, resolve_device
from mbq.errors import InputError

from helpers.study_tiny import N_CELLS, N_EPISODES, make_tiny_study, stored_episodes

NO_CUDA = not torch.cuda.is_available()


def _mbq(*args, cwd, env=None):
    import os

    e = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "mbq", *args], cwd=cwd, capture_output=True, text=True, env=e, timeout=600)


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_device_names_resolve_or_are_refused_in_one_line(monkeypatch):
    assert resolve_device("cpu") == torch.device("cpu")
    if NO_CUDA and not torch.backends.mps.is_available():
        assert resolve_device("auto") == torch.device("cpu")
        assert resolve_device(None) == torch.device("cpu")
    for bad in ("gpu", "cuda:x", "tpu"):
        with pytest.raises(InputError, match="unknown device"):
            resolve_device(bad)
    monkeypatch.setenv("MBQ_DEVICE", "nonsense")
    with pytest.raises(InputError, match="nonsense"):
        resolve_device(None)
    if NO_CUDA:
        for spec in ("cuda", "cuda:0", "cuda:3"):
            with pytest.raises(InputError, match="no CUDA device"):
                resolve_device(spec)


def test_memory_sizes_parse():
    assert parse_memory("8GiB") == 8 * 2**30 and parse_memory("500MB") == 500 * 10**6 and parse_memory("2e9") == 2 * 10**9
    assert parse_memory(None) is None
    for bad in ("8 parsecs", "-1GB", "abc", "10"):
        with pytest.raises(InputError):
            parse_memory(bad)


@pytest.mark.skipif(not NO_CUDA, reason="needs a machine without CUDA")
def test_plan_on_cuda_without_cuda_is_one_line_and_leaves_the_registry_as_it_was(tmp_path):
    ok = _mbq("plan", "--variant", "fp32", "--budget", "bA_nooracle", "--seeds", "1", "--episodes", "1",
              "--device", "cpu", cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    db = tmp_path / "mbq.db"
    before = _sha(db)
    for args in (["plan", "--variant", "uniform_int4", "--budget", "bA", "--seeds", "1", "--episodes", "1", "--device", "cuda"],
                 ["plan", "--variant", "fp32", "--budget", "bA", "--seeds", "1", "--episodes", "1", "--device", "quantum"],
                 ["plan", "--variant", "fp32", "--budget", "bA", "--seeds", "1", "--max-memory", "lots"]):
        r = _mbq(*args, cwd=tmp_path)
        assert r.returncode == 1, (args, r.stdout, r.stderr)
        lines = [x for x in r.stderr.splitlines() if x.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr
        assert _sha(db) == before
    # MBQ_DEVICE is the same rule
    r = _mbq("plan", "--variant", "fp32", "--budget", "bA", "--seeds", "1", "--episodes", "1", cwd=tmp_path,
             env={"MBQ_DEVICE": "cuda"})
    assert r.returncode == 1 and "no CUDA device" in r.stderr and _sha(db) == before


def _plan_registry(db, device, **kw):
    from mbq.db import open_registry
    from mbq.execute import plan_cells
    from mbq.plan import get_budget

    with open_registry(db) as reg:
        plan_cells(reg, model_ref="default", variants=["fp32", "uniform_int4"], budget=get_budget("bA_nooracle"),
                   seeds=[1], n_episodes=3, device=device, **kw)
        return [s.run.machines for s in reg.run_summaries()]


def test_auto_plans_on_the_cpu_exactly_as_the_cpu_and_records_the_device(tmp_path):
    if not NO_CUDA:
        pytest.skip("auto is a GPU here")
    m_auto = _plan_registry(tmp_path / "auto.db", "auto")
    _plan_registry(tmp_path / "cpu.db", "cpu")
    a, c = stored_episodes(tmp_path / "auto.db"), stored_episodes(tmp_path / "cpu.db")
    assert len(a) == 6 and a == c
    rec = m_auto[0][0]
    assert rec["device"] == "cpu" and rec["device_kind"] == "cpu" and rec["precision"] == "fp32"
    assert rec["torch"] == torch.__version__ and "cuda" in rec


def test_the_whole_planning_loop_makes_no_tensor_without_an_explicit_device(tmp_path):
    """torch's default device is `meta` (which cannot compute): any tensor the loop makes without
    naming its device lands there and fails; the planner is given the CPU explicitly."""
    _plan_registry(tmp_path / "ref.db", "cpu")
    torch.set_default_device("meta")
    try:
        _plan_registry(tmp_path / "meta.db", "cpu")
    finally:
        torch.set_default_device(None)
    assert stored_episodes(tmp_path / "meta.db") == stored_episodes(tmp_path / "ref.db")


def test_calibration_and_sensitivity_make_no_tensor_without_an_explicit_device():
    from mbq.model import load_model
    from mbq.quant import apply_variant, resolve_variant
    from mbq.quant.calib import CalibRecipe, collect
    from mbq.quant.sensitivity import SensitivitySettings, measure_sensitivity

    model = load_model("default")
    rv = resolve_variant("uniform_int4_gptq", model)
    settings = SensitivitySettings(bits=(4,), problems=2, samples=8, calib_episodes=1, units="block")
    ref_q = apply_variant(model, rv)
    ref_s = measure_sensitivity(model, settings)
    torch.set_default_device("meta")
    try:
        data = collect(model, CalibRecipe(episodes=2))
        q = apply_variant(model, rv)
        sens = measure_sensitivity(model, settings)
    finally:
        torch.set_default_device(None)
    assert data.images.device.type == "cpu"
    assert all(torch.equal(a, b) for a, b in zip(q.state_dict().values(), ref_q.state_dict().values()))
    assert [r.to_dict() for r in sens.rows] == [r.to_dict() for r in ref_s.rows]


def test_planning_in_memory_bounded_calls_gives_the_same_outcomes(tmp_path):
    """--max-memory small enough that CEM sends its candidates through the model a few episodes at a
    time: every outcome is bit-identical to planning all episodes in one call."""
    from mbq.model import load_model
    from mbq.model.rowblocks import memory_limit
    from mbq.plan import get_budget
    from mbq.plan.cem import _episodes_per_call

    model = load_model("default")
    b = get_budget("bA_nooracle")
    row = model.rollout_row_bytes(b.goal_H)
    with memory_limit(row * b.samples * 2):  # two episodes' candidates per call
        assert _episodes_per_call(model, b.goal_H, b.samples) == 2
    assert _episodes_per_call(model, b.goal_H, b.samples) is None  # the CPU without a limit: one call
    chunked = _plan_registry(tmp_path / "chunked.db", "cpu", max_memory=row * b.samples * 2)
    _plan_registry(tmp_path / "whole.db", "cpu")
    assert stored_episodes(tmp_path / "chunked.db") == stored_episodes(tmp_path / "whole.db")
    assert chunked[0][0]["max_memory"] == row * b.samples * 2


def test_a_reduced_precision_variant_is_its_own_variant_and_is_recorded(tmp_path):
    from mbq.db import open_registry

    r = _mbq("plan", "--variant", "uniform_int4", "--precision", "bf16", "--variant", "fp32", "--budget", "bA_nooracle",
             "--seeds", "1", "--episodes", "1", "--device", "cpu", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    with open_registry(tmp_path / "mbq.db", readonly=True) as reg:
        runs = {s.variant: s for s in reg.run_summaries()}
    assert set(runs) == {"uniform_int4@bf16", "fp32@bf16"}
    assert runs["fp32@bf16"].variant_hash != runs["uniform_int4@bf16"].variant_hash
    assert {m["precision"] for s in runs.values() for m in s.run.machines} == {"bf16"}
    bad = _mbq("plan", "--variant", "fp32@fp8", "--budget", "bA", "--seeds", "1", cwd=tmp_path)
    assert bad.returncode == 1 and "compute precision" in bad.stderr


def test_a_dask_cluster_with_worker_resources_plans_each_worker_on_its_own_device(tmp_path):
    distributed = pytest.importorskip("distributed")
    from mbq.db import open_registry
    from mbq.study import load_study
    from mbq.study.executors import DaskExecutor, LocalExecutor, SerialExecutor
    from mbq.study.runner import resolve_study, run_study

    def run(folder, executor):
        study = make_tiny_study(folder)
        with open_registry(folder / "mbq.db") as reg:
            rs = resolve_study(load_study(study), reg)
            out = run_study(reg, rs, folder / "out", executor=executor, analyse=False, device="auto")
            machines = [m for s in reg.run_summaries() for m in s.run.machines]
        assert out.cells_planned == N_CELLS and out.episodes_planned == N_EPISODES
        return stored_episodes(folder / "mbq.db"), machines

    serial, _ = run(tmp_path / "serial", SerialExecutor())
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  resources={"device": 1}) as cluster:
        ex = DaskExecutor(cluster.scheduler_address, resources={"device": 1}, devices=["cpu", "cpu"])
        try:
            ex.connect()
            assert "device=1" in ex.describe()
            dask, machines = run(tmp_path / "dask", ex)
        finally:
            ex.close()
    assert dask == serial
    assert {m["device"] for m in machines} == {"cpu"} and len({m["worker"] for m in machines}) == 2

    local, machines = run(tmp_path / "local", LocalExecutor(2, threads=1, devices=["cpu", "cpu"]))
    assert local == serial and len({m["worker"] for m in machines}) == 2


def test_training_makes_no_tensor_without_an_explicit_device_and_the_cpu_weights_are_unchanged():
    """Both encoder objectives (masked patches, DINO self-distillation) and the predictor passes train
    under torch's default device `meta` with the CPU given explicitly, to the very same weights."""
    import dataclasses

    from mbq.model.corpus import CorpusSpec
    from mbq.model.pretrain import DinoSpec
    from mbq.model.train import TRAIN_PRESETS, train_world_model, training_trajectories

    data = training_trajectories(TRAIN_PRESETS["tiny"].data, img_size=16)
    masked = dataclasses.replace(TRAIN_PRESETS["tiny"], enc_epochs=0.5, pred_epochs=0.5, tune_epochs=0.2)
    dino = dataclasses.replace(masked, enc_objective="dino", corpus=CorpusSpec(size=96, seed=1),
                               dino=DinoSpec(prototypes=16, head_hidden=8, head_bottleneck=8, n_local=1), enc_batch=32)
    for tc in (masked, dino):
        ref = train_world_model("tiny", data, config=tc, seed=3).model.state_dict()
        torch.set_default_device("meta")
        try:
            got = train_world_model("tiny", data, config=tc, seed=3, device="cpu").model.state_dict()
        finally:
            torch.set_default_device(None)
        assert all(torch.equal(ref[k], got[k]) for k in ref)


def test_train_on_cuda_without_cuda_is_one_line(tmp_path):
    if not NO_CUDA:
        pytest.skip("CUDA is here")
    r = _mbq("train", "--preset", "tiny", "--device", "cuda", "--out", str(tmp_path / "ck"), cwd=tmp_path)
    assert r.returncode == 1 and r.stderr.startswith("error:") and "no CUDA device" in r.stderr
    assert not (tmp_path / "ck").exists()


def test_a_model_without_stored_episodes_gets_a_projected_estimate_before_planning(tmp_path):
    """The registry has episodes of another model only: the estimate is projected from this model's
    own FLOPs and a timed step, not borrowed from the other model's episodes."""
    from mbq.estimate import estimate_cell, flop_estimate, needs_projection
    from mbq.model import build_model, load_model, save_checkpoint
    from mbq.plan import get_budget

    b = get_budget("bA")
    est = flop_estimate(load_model("default"), b)
    assert est.rough and est.n_measured == 0 and est.seconds_per_episode > 0 and "TFLOP" in est.describe()
    big = build_model("wall-small", seed=0)
    assert flop_estimate(big, b).seconds_per_episode > 0
    assert needs_projection(None)
    ok = _mbq("plan", "--variant", "fp32", "--budget", "bA_nooracle", "--seeds", "1", "--episodes", "1", cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    save_checkpoint(build_model("tiny", seed=1), tmp_path / "tiny-model")
    r = _mbq("plan", "--model", str(tmp_path / "tiny-model"), "--variant", "fp32", "--budget", "bA_nooracle",
             "--seeds", "1", "--episodes", "1", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "projected from this model's rollout FLOPs" in r.stdout and "other models" not in r.stdout
    from mbq.db import open_registry

    with open_registry(tmp_path / "mbq.db", readonly=True) as reg:
        s = reg.run_summaries()
    other = [x for x in s if x.model != "default"][0]
    assert needs_projection(estimate_cell([x for x in s if x.model == "default"], b, model_hash=other.model_hash))


def test_stats_says_when_the_compared_episodes_come_from_several_kinds_of_device(tmp_path):
    from mbq.db import open_registry

    r = _mbq("plan", "--variant", "fp32", "--variant", "uniform_int4", "--budget", "bA_nooracle", "--seeds", "1",
             "--episodes", "2", "--device", "cpu", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    one = _mbq("stats", "paired", "fp32", "uniform_int4", cwd=tmp_path)
    assert one.returncode == 0 and "more than one kind of device" not in one.stdout
    with open_registry(tmp_path / "mbq.db") as reg:  # as if uniform_int4's run had been planned on a GPU too
        run = [s for s in reg.run_summaries() if s.variant == "uniform_int4"][0].run
        reg.record_run_machine(run.id, {**run.machines[0], "device": "cuda:0 GPU", "device_kind": "cuda"})
    two = _mbq("stats", "paired", "fp32", "uniform_int4", cwd=tmp_path)
    text = " ".join(two.stdout.split())
    assert two.returncode == 0 and "more than one kind of device" in text and "uniform_int4/bA_nooracle: cpu, cuda" in text


def test_out_of_device_memory_is_one_line_naming_max_memory_and_keeps_finished_episodes(tmp_path, monkeypatch):
    """A device that runs out of memory mid-run (injected: the model's rollout raises torch's own
    OutOfMemoryError from the second planner call on) fails the run with one line that names
    --max-memory; the episode planned before it is stored and a rerun plans only the rest."""
    from mbq.db import open_registry
    from mbq.errors import ResourceError
    from mbq.execute import plan_cells
    from mbq.model.world import WorldModelNet
    from mbq.plan import get_budget

    real = WorldModelNet.rollout
    calls = {"episodes_started": 0}  # planner calls made (one episode each: max_batch=1)

    def rollout(self, z0, actions):
        if calls["episodes_started"] >= 2:
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB")
        return real(self, z0, actions)

    import mbq.plan.mpc as mpc

    real_plan = mpc.plan_episodes

    def counting(*a, **k):
        calls["episodes_started"] += 1
        return real_plan(*a, **k)

    monkeypatch.setattr(WorldModelNet, "rollout", rollout)
    monkeypatch.setattr("mbq.plan.plan_episodes", counting)
    b = get_budget("bA_nooracle")
    with open_registry(tmp_path / "mbq.db") as reg:
        with pytest.raises(ResourceError) as e:
            plan_cells(reg, model_ref="default", variants=["fp32"], budget=b, seeds=[1], n_episodes=3,
                       device="cpu", max_batch=1)
        msg = str(e.value)
        assert "--max-memory" in msg and "\n" not in msg and "1 episode(s) that finished are committed" in msg
        (s,) = reg.run_summaries()
        assert s.run.state == "failed" and s.n_done == 1
    monkeypatch.setattr(WorldModelNet, "rollout", real)
    with open_registry(tmp_path / "mbq.db") as reg:
        out = plan_cells(reg, model_ref="default", variants=["fp32"], budget=b, seeds=[1], n_episodes=3, device="cpu")
        assert out.planned == 2
