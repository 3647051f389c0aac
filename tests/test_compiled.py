"""The compiled rollout path (MBQ_COMPILE, mbq.kernels.compiled) agrees with eager on a planning problem:
the same outcome, and actions and latents within the documented tolerance. Skipped where Inductor
cannot build CPU kernels (no C++ compiler)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mbq.errors import ConfigError
from mbq.kernels import compiled as kc
from mbq.kernels.paths import kernel_path
from mbq.model import build_model
from mbq.plan import Budget, plan_episodes
from mbq.plan.bench import bench_specs
from mbq.plan.protocol import Latent

needs_inductor = pytest.mark.skipif(not kc.inductor_available(), reason="Inductor cannot compile here (no C++ compiler)")
TINY = Budget("tiny", goal_H=2, opt_steps=2, max_iter=2, samples=16, topk=4, oracle_stop="none")


def test_an_unknown_compile_mode_is_refused(monkeypatch):
    monkeypatch.setenv("MBQ_COMPILE", "turbo")
    with pytest.raises(ConfigError, match="valid: off, inductor"):
        kc.compile_mode()


@needs_inductor
def test_compiled_and_eager_plan_alike(monkeypatch, capfd):
    kc.forget()
    m = build_model("tiny", seed=0).eval()
    specs = bench_specs(2)
    monkeypatch.setenv("MBQ_COMPILE", "off")
    eager = plan_episodes(m, specs, TINY)
    assert kernel_path(m).startswith("fp32 eager")
    g = torch.Generator().manual_seed(1)
    P, dv, dp = m.config.num_patches, m.config.visual_dim, m.config.proprio_emb_dim
    z0 = Latent(torch.randn(16, 1, P, dv, generator=g), torch.randn(16, 1, dp, generator=g))
    acts = torch.randn(16, 2, m.frameskip * m.action_dim, generator=g)
    with torch.inference_mode():
        ref = m.rollout(z0, acts)
    monkeypatch.setenv("MBQ_COMPILE", "inductor")
    with torch.inference_mode():
        got = m.rollout(z0, acts)
    compiled = plan_episodes(m, specs, TINY)
    assert kernel_path(m).startswith("fp32 predictor compiled (inductor)")
    assert "warning" not in capfd.readouterr().err  # it really compiled (no fallback)
    assert torch.allclose(got.visual, ref.visual, atol=kc.COMPILED_ATOL, rtol=0)
    for a, b in zip(eager, compiled):
        assert a.success == b.success and a.mpc_iters == b.mpc_iters and a.env_steps == b.env_steps
        np.testing.assert_allclose(np.asarray(a.actions), np.asarray(b.actions), atol=kc.COMPILED_ATOL, rtol=0)
        assert abs(a.final_dist - b.final_dist) <= 1e-3
    kc.forget()


@needs_inductor
@pytest.mark.parametrize("mode", [m for m in kc.MODES if m != "off"])
def test_every_compile_mode_compiles(mode, capfd):
    kc.forget()
    lin = torch.nn.Sequential(torch.nn.LayerNorm(8), torch.nn.Linear(8, 4)).eval()
    x = torch.randn(5, 8, generator=torch.Generator().manual_seed(0))
    fn = kc.compiled_predictor(lin, mode)
    with torch.inference_mode():
        ref, got = lin(x), fn(x)
    assert "warning" not in capfd.readouterr().err  # compiled, not the eager fallback
    assert torch.allclose(got, ref, atol=kc.COMPILED_ATOL, rtol=0)
    kc.forget()


def test_a_refused_compile_falls_back_to_eager_with_one_warning(monkeypatch, capfd):
    kc.forget()

    def refuse(*a, **k):
        raise RuntimeError("no compiling today")

    monkeypatch.setattr(torch, "compile", refuse)
    lin = torch.nn.Linear(3, 2).eval()
    x = torch.ones(4, 3)
    fn = kc.compiled_predictor(lin, "inductor")
    with torch.inference_mode():
        assert torch.equal(fn(x), lin(x)) and torch.equal(fn(x), lin(x))
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warning: torch.compile of the predictor failed (RuntimeError: no compiling today)")
    kc.forget()
