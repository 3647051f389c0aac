"""`mbq bench` and mbq.bench: the quick benchmark end to end, the analytic FLOP formula, the study
projection, and the CUDA error path. No timed assertions: speed is printed, not tested."""

from __future__ import annotations

import json

import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode
from typer.testing import CliRunner

from mbq.bench import machine_info, project_study, rollout_flops
from mbq.bench.flops import rollout_attention_flops
from mbq.bench.suite import check_device
from mbq.cli import app
from mbq.errors import ConfigError
from mbq.model import ModelConfig, build_model
from mbq.model.fused import flop_formulas
from mbq.plan.protocol import Latent

runner = CliRunner()


@pytest.mark.parametrize("num_hist,horizon", [(1, 3), (3, 4)])
def test_analytic_rollout_flops_equal_torchs_count(num_hist, horizon):
    cfg = ModelConfig.from_dict({**build_model("tiny", device="meta").config.to_dict(), "num_hist": num_hist})
    m = build_model(cfg).eval()
    g = torch.Generator().manual_seed(0)
    z0 = Latent(torch.randn(40, 1, cfg.num_patches, cfg.visual_dim, generator=g),
                torch.randn(40, 1, cfg.proprio_emb_dim, generator=g))
    acts = torch.randn(40, horizon, cfg.model_action_dim, generator=g)
    counter = FlopCounterMode(display=False, custom_mapping=flop_formulas())  # + the fused MLP op
    # the math backend spells attention out as matrix products, which the counter sees
    with torch.inference_mode(), sdpa_kernel(SDPBackend.MATH), counter:
        m.rollout(z0, acts)
    assert counter.get_total_flops() == rollout_flops(cfg, 40, horizon)
    # the attention part: the math backend's batched products (Q K^T and A V); the rest are the Linears
    bmm = sum(n for op, n in counter.get_flop_counts()["Global"].items() if "bmm" in str(op))
    assert bmm == rollout_attention_flops(cfg, 40, horizon) > 0


def test_paper_projection_counts_each_configuration_once():
    m = build_model("wall-small", device="meta")
    p = project_study("paper", m, {"bA": 1.0, "bB": 2.0})
    # 13 x 3 frontier + 8 x 2 budget check + 5 x 2 retention, of which ret0/ret100_tail repeat
    # uniform_int4/mixed_int4 at bA for seeds 1 and 2
    assert (p.declared_runs, p.runs, p.episodes) == (65, 61, 610)
    assert p.seconds == pytest.approx((39 + 6) * 10 * 1.0 + 16 * 10 * 2.0)
    with pytest.raises(ConfigError):
        project_study("paper", m, {"bA": 1.0})


def test_machine_info_names_the_machine():
    info = machine_info()
    assert info.cores >= 1 and info.threads == torch.get_num_threads() and info.torch == torch.__version__
    assert info.cpu and info.device == "cpu"


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error without CUDA")
def test_cuda_without_cuda_is_one_clear_error():
    with pytest.raises(ConfigError, match="CUDA is not available"):
        check_device("cuda")
    res = runner.invoke(app, ["bench", "--device", "cuda", "--model", "tiny", "--quick"])
    assert res.exit_code == 1
    assert "no CUDA device" in res.output and "Traceback" not in res.output
    assert runner.invoke(app, ["bench", "--device", "tpu"]).exit_code != 0


def test_quick_bench_end_to_end_json():
    res = runner.invoke(app, ["bench", "--model", "tiny", "--quick", "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["quick"] and d["machine"]["threads"] == 1 and d["episodes"] == 2
    a, b = d["throughput"]
    assert a["budget"] == "bA_quick" and b["budget"] == "bB_quick"
    assert a["identical"] is True and a["loop_s"] > 0 and a["speedup"] > 0
    assert 0 <= a["signals_rel_diff"] < 1e-3  # the signals' last bits may depend on the batch
    assert d["rollout"]["flops"] > 0 and 0 < d["rollout_fraction"] and d["matmul_peak"] > 0
    assert d["rollout_cpu_fraction"] > 0 and d["matmul_peak_cpu"] > 0
    one = d["rollout_one"]
    assert one["sequences"] * 2 == d["rollout"]["sequences"] and one["flops"] * 2 == d["rollout"]["flops"]
    assert d["rollout_batching_gain"] == pytest.approx(d["rollout"]["rate"] / one["rate"])
    bd = d["breakdown"]  # one thread's profiled rollout, split by op kind
    assert set(bd["seconds"]) == {"gemm", "attention", "layer_norm", "other ops", "between ops"}
    assert bd["seconds"]["gemm"] > 0 and bd["seconds"]["attention"] > 0 and bd["seconds"]["layer_norm"] > 0
    assert 0 < bd["gemm_flops"] < bd["flops"] == d["rollout"]["flops"] and bd["all_free_rate"] > bd["gemm_rate"]
    rows = {r["variant"]: r for r in d["variants"]}
    assert set(rows) == {"fp32", "uniform_int4", "w8a8"}
    assert rows["w8a8"]["method"] == "w8a8" and len({r["content_hash"] for r in rows.values()}) == 3
    assert rows["uniform_int4"]["disk_bytes"] < rows["fp32"]["disk_bytes"]
    assert rows["fp32"]["load_ratio_vs_fp32"] == 1.0
    for r in rows.values():
        assert r["peak_rss_bytes"] > 50 * 2**20 and r["load_s"] > 0 and r["plan_s_per_episode"] > 0
    assert d["w8a8_rollout_ratio"] > 0 and d["w8a8_plan_ratio"] > 0
    assert d["plan_peak_rss_bytes"] > 50 * 2**20
    assert d["projection"]["study"] == "paper" and d["projection"]["seconds"] > 0
    assert d["projection"]["cpu_seconds"] > 0 and d["projection"]["idle_seconds"] > 0
    # the DINO-WM episode part (tiny under --quick): fp32 and w8a8 timed, the other paths probed
    ep = {p["path"]: p for p in d["episode"]["paths"]}
    assert set(ep) == {"fp32", "w8a8", "weight_int8", "weight_int4", "bf16"}
    assert ep["fp32"]["s_per_episode"] > 0 and ep["fp32"]["kernel_path"].startswith("fp32 eager")
    assert "w8a8: " in ep["w8a8"]["kernel_path"] and ep["w8a8"]["s_per_episode"] > 0
    for name in ("weight_int8", "weight_int4", "bf16"):  # timed where the probe passed, else the verdict says why
        assert (ep[name]["s_per_episode"] or 0) > 0 or ep[name]["verdict"].startswith("refused by its probe")
    names = [t["name"] for t in d["targets"]]
    assert len(names) == 3 and "matmul peak" in names[0] and "paper" in names[1] and "episode" in names[2]
    assert all(t["met"] is None for t in d["targets"])  # --quick measures nothing worth a verdict
    assert d["machine"]["vector"] is not None and "load" in d["machine"] and "onednn" in d["machine"]


def test_quick_bench_prints_the_tables():
    res = runner.invoke(app, ["bench", "--model", "tiny", "--quick", "--episodes", "1"])
    assert res.exit_code == 0, res.output
    out = res.stdout
    for key in ("machine:", "torch ", "threads", "episodes/min", "batched / loop", "matmul peak", "fraction",
                "peak RSS MiB", "load / fp32", "in one episode's layout", "w8a8 vs fp32", "mbq plan at bA_quick", "study 'paper' projected",
                "load average", "oneDNN", "seconds per bA_quick episode", "where one thread's rollout time goes", "Targets (issue 22)", "n/a (--quick)"):
        assert key in out, key
    assert "w8a8" in out and "uniform_int4" in out


def test_gpu_comparison_code_path_runs_on_the_cpu():
    # the --device cuda flow (fp32, then the model cast to half precision), on the device we have
    from mbq.bench import run_gpu_bench

    rep = run_gpu_bench("tiny", device="cpu", quick=True, episodes=1)
    assert rep.fp32.episodes == rep.fp16.episodes == 1 and rep.budget == "bA_quick"
    assert rep.fp32.batched_s > 0 and rep.fp16.batched_s > 0 and rep.matmul_peak > 0
    assert set(rep.to_dict()) >= {"fp32", "fp16", "machine", "model"}


def test_targets_say_missed_with_the_figure():
    from mbq.bench.machine import machine_info
    from mbq.bench.measure import RolloutRate
    from mbq.bench.suite import BenchReport, StudyProjection

    roll = RolloutRate(3000, 9, int(40e9), 1.0, 1.0)  # 40 GFLOP/s against a 100 GFLOP/s peak
    proj = StudyProjection("paper", 61, 65, 610, 1200.0, {"bA": 1.9, "bB": 2.5}, 1800.0, 2)
    rep = BenchReport(machine_info(), "m", False, 10, [], 100e9, roll, 100e9, projection=proj)
    t = rep.targets()
    assert [x.met for x in t] == [False, False]
    assert t[0].measured.startswith("eager 40.0% wall") and t[0].why and "compiled" not in t[0].measured
    assert "15.0 min on 2 cores" in t[1].measured and "1.90 s per bA episode" in t[1].why
    rep2 = BenchReport(machine_info(), "m", False, 10, [], 100e9, RolloutRate(3000, 9, int(60e9), 1.0, 1.0), 100e9,
                       projection=StudyProjection("paper", 61, 65, 610, 400.0, {"bA": 0.6}, 600.0, 2))
    assert [x.met for x in rep2.targets()] == [True, True]
    from mbq.bench.suite import CompiledRollout

    comp = CompiledRollout("inductor", RolloutRate(3000, 9, int(40e9), 0.8, 0.8), 60.0, "fp32 predictor compiled (inductor)")
    rep3 = BenchReport(machine_info(), "m", False, 10, [], 100e9, roll, 100e9, rollout_compiled=comp)
    assert "compiled (inductor, opt-in) 50.0% wall" in rep3.targets()[0].measured
    assert rep3.to_dict()["rollout_compiled"]["speedup"] == pytest.approx(1.25)


def test_bench_core_stays_free_of_front_end_modules():
    import subprocess
    import sys

    code = ("import sys, mbq.bench, mbq.quant.w8a8, mbq.model.rowblocks; "
            "print([m for m in ('typer', 'rich', 'sqlmodel', 'mbq.db', 'matplotlib') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_breakdown_says_what_fusing_could_give():
    from mbq.bench.machine import machine_info
    from mbq.bench.measure import RolloutBreakdown, RolloutRate
    from mbq.bench.suite import BenchReport, StudyProjection

    # 40 GFLOP/s against a 100 GFLOP/s peak; one thread: 0.6 s of GEMMs (36 GFLOP, 60 GFLOP/s) in 1.0 s
    secs = {"gemm": 0.6, "attention": 0.2, "layer_norm": 0.1, "other ops": 0.05, "between ops": 0.05}
    bd = RolloutBreakdown(secs, int(36e9), int(40e9))
    assert bd.total_s == pytest.approx(1.0) and bd.share("attention") == pytest.approx(0.2)
    assert bd.gemm_rate == pytest.approx(60e9) and bd.all_free_rate == pytest.approx(40e9 / 0.6)
    proj = StudyProjection("paper", 61, 65, 610, 1200.0, {"bA": 1.9}, 1800.0, 2)
    rep = BenchReport(machine_info(), "m", False, 10, [], 100e9, RolloutRate(3000, 9, int(40e9), 1.0, 1.0), 100e9,
                      projection=proj, breakdown=bd)
    roll, study = rep.targets()[:2]
    # 55 % of the peak allows 40e9 / 55e9 = 0.727 s: the 0.4 s outside the GEMMs must shrink to 0.127 s
    assert "60% of the peak" in roll.why and "would have to shrink by 68%" in roll.why and "attention 20%" in roll.why
    assert "1.88x faster" in study.why and "at most 1.67x" in study.why  # 900 s of CPU per core vs 480 s
    out = BenchReport(machine_info(), "m", False, 10, [], 100e9, RolloutRate(3000, 9, int(40e9), 1.0, 1.0), 100e9,
                      breakdown=RolloutBreakdown({**secs, "gemm": 0.9}, int(36e9), int(40e9))).targets()[0]
    assert "out of reach" in out.why  # 0.9 s of GEMMs already exceeds the 0.727 s the target allows


def test_throughput_repeats_time_both_ways_and_keep_the_fastest():
    from mbq.bench.measure import throughput
    from mbq.bench.suite import QUICK_BUDGETS, bench_specs

    model = build_model("tiny", seed=0).eval()
    one = throughput(model, QUICK_BUDGETS["bA"], bench_specs(1), loop=True, repeat=1)
    two = throughput(model, QUICK_BUDGETS["bA"], bench_specs(1), loop=True, repeat=2)
    for t in (one, two):
        assert t.identical is True and t.loop_s > 0 and t.batched_s > 0 and t.signals_rel_diff < 1e-3
    assert two.success_rate == one.success_rate  # planning is deterministic across repeats
    assert throughput(model, QUICK_BUDGETS["bA"], bench_specs(1), repeat=2).loop_s is None
