"""Per-machine honesty: kernel probes in a child process (a real crash leaves mbq on the fp32 path with
one warning line), the machine record stored with every run, shown by `mbq runs show`."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from mbq.cli import app
from mbq.kernels import kernel_path, machine_record
from mbq.kernels import probe as kp
from mbq.kernels.machine import cpu_model, describe_machine, vector_extensions
from mbq.model import build_model
from mbq.plan.protocol import Latent
from mbq.quant import apply_variant, resolve_variant
from mbq.quant import w8a8 as w8

runner = CliRunner()


@pytest.fixture
def fresh_probes(monkeypatch):
    kp.forget()
    monkeypatch.setattr(w8, "_INT_MM_SHAPES", {})
    yield
    kp.forget()


def test_vector_extensions_come_from_the_cpu_flags():
    info = "processor\t: 0\nflags\t\t: fpu sse avx avx2 fma avx512f avx512_vnni amx_tile amx_int8\n"
    assert vector_extensions(info) == ["AVX2", "FMA", "AVX-512", "AVX-512-VNNI", "AMX", "AMX-INT8"]
    assert vector_extensions("flags\t: fpu sse avx avx2 fma\n") == ["AVX2", "FMA"]
    rec = machine_record("fp32 eager")
    assert rec["cpu"] == cpu_model() and rec["torch"] == torch.__version__ and rec["kernel_path"] == "fp32 eager"
    assert rec["cpu"] in describe_machine(rec) and torch.__version__ in describe_machine(rec)


def test_a_crashing_probe_leaves_w8a8_on_the_fp32_path_with_one_warning_line(monkeypatch, capfd, fresh_probes, tmp_path):
    # a cache file of its own: the session's holds the real int_mm's verdict at these shapes when another
    # test (tests/test_w8a8.py) probed them first in this worker, and the crashing stand-in would not run
    monkeypatch.setenv("MBQ_KERNEL_CACHE", str(tmp_path / "kernel-cache"))
    # the probe's child really dies (SIGSEGV through ctypes), as _weight_int8pack_mm does on AVX2 at K = 404
    monkeypatch.setitem(kp.KERNELS, "int_mm", kp.Kernel("int_mm", "torch._int_mm (int8 x int8 -> int32)",
                                                        "the exact float32 product of the int8 codes",
                                                        "kernel_crash:segfault"))
    m = build_model("tiny", seed=0).eval()
    q = apply_variant(m, resolve_variant("w8a8", m))  # probes the int8 layers' shapes before first use
    g = torch.Generator().manual_seed(0)
    P, dv, dp = m.config.num_patches, m.config.visual_dim, m.config.proprio_emb_dim
    z0 = Latent(torch.randn(40, 1, P, dv, generator=g), torch.randn(40, 1, dp, generator=g))
    acts = torch.randn(40, 3, m.frameskip * m.action_dim, generator=g)
    with torch.inference_mode():
        out = q.rollout(z0, acts)
        out2 = q.rollout(z0, acts)
    assert torch.isfinite(out.visual).all() and torch.equal(out.visual, out2.visual)
    lines = [ln for ln in capfd.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert lines[0].startswith("warning: torch._int_mm") and "crashed" in lines[0] and "SIGSEGV" in lines[0]
    assert "exact float32 product" in lines[0]
    shapes = {(l.in_features, l.out_features) for l in q.modules() if isinstance(l, w8.W8A8Linear)}
    assert shapes and not any(w8.uses_int_mm(k, n) for k, n in shapes)
    assert "exact float32 products (torch._int_mm refused by its probe: crashed)" in kernel_path(q)
    # the verdict is cached for this machine: a new process (here: a cleared memo) does not probe again
    cached = json.loads(kp.cache_path().read_text())
    assert any(k.startswith(kp.machine_key() + "/int_mm/") and v["status"] == "crashed" for k, v in cached.items())
    kp.forget()
    monkeypatch.setitem(kp.KERNELS, "int_mm", kp.Kernel("int_mm", "x", "y", "kernel_crash:does_not_exist"))
    assert kp.probe("int_mm", [(kp.PROBE_M, k, n) for k, n in sorted(shapes)], warn=False).status == "crashed"


def test_a_fast_probe_is_used_and_a_missing_kernel_is_not(monkeypatch, fresh_probes):
    monkeypatch.setitem(kp.KERNELS, "int_mm", kp.Kernel("int_mm", "k", "f", "kernel_crash:fast"))
    assert kp.probe("int_mm", [(8, 3, 5)]).ok
    assert w8.uses_int_mm(3, 5) == w8.INT_MM_CPU


def test_plan_records_the_machine_and_runs_show_prints_it(tmp_path, monkeypatch):
    from mbq.model import save_checkpoint

    ckpt = save_checkpoint(build_model("tiny"), tmp_path / "tiny-model")
    (tmp_path / "budgets.toml").write_text("[budgets.tiny]\ngoal_H = 2\nopt_steps = 1\nmax_iter = 1\nsamples = 16\ntopk = 4\n")
    monkeypatch.setenv("MBQ_BUDGETS", str(tmp_path / "budgets.toml"))
    monkeypatch.setenv("MBQ_MODEL", str(ckpt))
    r = runner.invoke(app, ["plan", "--budget", "tiny", "--variant", "fp32", "--episodes", "1"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["runs", "show", "1", "--json"])
    assert r.exit_code == 0, r.output
    machines = json.loads(r.output)["machines"]
    assert len(machines) == 1 and machines[0]["cpu"] == cpu_model() and machines[0]["torch"] == torch.__version__
    assert machines[0]["kernel_path"].startswith("fp32 eager")
    r = runner.invoke(app, ["runs", "show", "1"])
    assert r.exit_code == 0 and f"machine: {cpu_model()}" in r.output and "kernel path fp32 eager" in r.output
    from mbq.db import open_registry

    with open_registry(tmp_path / "mbq.db") as reg:
        assert reg.provenance()["machines"] == machines


@pytest.mark.skipif(not __import__("mbq.kernels.int4", fromlist=["available"]).available(),
                    reason="this torch has no CPU int4 kernel")
def test_int4_kernel_packs_groups_and_pads_odd_widths():
    from mbq.kernels import checks, int4

    g = torch.Generator().manual_seed(3)
    for k in (64, 68, 404):  # 68 and 404 (mbq's and DINO-WM's predictor widths) are padded to 96 and 416
        w, x = torch.randn(24, k, generator=g), torch.randn(10, k, generator=g)
        packed, sz, deq = int4.pack(w)
        assert deq.shape == w.shape and (deq - w).abs().max() <= (w.max() - w.min()) / 15  # 4-bit codes
        y = int4.matmul(x, packed, sz, k, 24)
        torch.testing.assert_close(y, torch.nn.functional.linear(x, deq), rtol=1e-4, atol=1e-4)
    assert checks.weight_int4pack_mm([(16, 68, 24)])["ratio"] > 0
