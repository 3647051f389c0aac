"""The row-blocked, thread-parallel rollout path (mbq.model.rowblocks) computes what one batch does."""

from __future__ import annotations

import pytest
import torch

from mbq.model import build_model, rowblocks
from mbq.plan.protocol import Latent


def test_block_bounds_cover_every_row_once_in_big_enough_blocks():
    for n in (1, 31, 32, 33, 100, 1000, 3001):
        for per in (1, 32, 128):
            b = rowblocks.block_bounds(n, per)
            assert b[0][0] == 0 and b[-1][1] == n
            assert all(hi0 == lo1 for (_, hi0), (lo1, _) in zip(b, b[1:]))
            sizes = [hi - lo for lo, hi in b]
            assert max(sizes) - min(sizes) <= 1
            if n >= per:
                assert min(sizes) >= per
    assert rowblocks.rows_per_block(16) == 128 and rowblocks.rows_per_block(196) == rowblocks.MIN_BLOCK_ROWS


def _inputs(m, b, h, seed=0):
    g = torch.Generator().manual_seed(seed)
    z0 = Latent(torch.randn(b, 1, m.config.num_patches, m.config.visual_dim, generator=g),
                torch.randn(b, 1, m.config.proprio_emb_dim, generator=g))
    return z0, torch.randn(b, h, m.config.model_action_dim, generator=g)


@pytest.mark.parametrize("threads", [1, 2])
def test_blocked_rollout_equals_one_batch(monkeypatch, threads):
    monkeypatch.setattr(rowblocks, "BLOCK_TOKENS", 64)  # tiny: 4 patches -> 32-row blocks
    m = build_model("tiny", seed=3).eval()
    z0, a = _inputs(m, 150, 4)
    torch.set_num_threads(threads)
    try:
        with torch.inference_mode():
            calls = []
            orig = m._rollout_batch
            monkeypatch.setattr(m, "_rollout_batch", lambda z, x: calls.append(x.shape[0]) or orig(z, x))
            out = m.rollout(z0, a)
            monkeypatch.undo()
            dense = m._rollout_batch(z0, a)
        with torch.no_grad():
            monkeypatch.setattr(rowblocks, "BLOCK_TOKENS", 64)
            out_ng = m.rollout(z0, a)
    finally:
        torch.set_num_threads(1)
    assert sorted(calls) == [37, 37, 38, 38]  # really cut into blocks
    assert torch.equal(out.visual, dense.visual) and torch.equal(out.proprio, dense.proprio)
    assert torch.equal(out_ng.visual, dense.visual) and not out_ng.visual.is_inference()
    assert torch.get_num_threads() == 1  # restored after the pool ran


def test_rollout_with_grad_stays_one_differentiable_batch(monkeypatch):
    monkeypatch.setattr(rowblocks, "BLOCK_TOKENS", 64)
    m = build_model("tiny", seed=3)
    z0, a = _inputs(m, 80, 2)
    out = m.rollout(z0, a)
    out.visual.sum().backward()
    assert m.predictor.transformer.layers[0][0].to_qkv.weight.grad is not None


def test_small_calls_run_single_threaded_and_restore_the_count(monkeypatch):
    m = build_model("tiny", seed=3).eval()
    seen = []
    orig = m.encode_visual
    monkeypatch.setattr(m, "encode_visual", lambda im: seen.append(torch.get_num_threads()) or orig(im))
    g = torch.Generator().manual_seed(1)
    imgs = torch.randint(0, 256, (8, 16, 16, 3), dtype=torch.uint8, generator=g)
    prop = torch.rand(8, 2, generator=g) * 50 + 7
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with torch.inference_mode():
            z2 = m.encode(imgs, prop)
        after = torch.get_num_threads()
        torch.set_num_threads(1)
        with torch.inference_mode():
            z1 = m.encode(imgs, prop)
    finally:
        torch.set_num_threads(before)  # leave this worker's other tests the thread count they had
    assert seen == [1, 1] and after == 2
    assert torch.equal(z1.visual, z2.visual) and torch.equal(z1.proprio, z2.proprio)
