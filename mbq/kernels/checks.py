"""What the kernel probes run in their child process (mbq.kernels.probe): each takes the (M, K, N)
shapes mbq is about to use, checks the kernel against the float32 path it would replace at every
shape, and returns {"ratio": float32 time / kernel time} summed over the shapes.

A missing kernel raises NotImplementedError; a result off by more than the kernel's tolerance raises
WrongResult; a crash inside the kernel takes the child down, which the parent reads as "crashed".
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch
import torch.nn.functional as F

from mbq.kernels.probe import best_times


class WrongResult(Exception):
    """The kernel ran but its result is not the float32 path's (within its tolerance)."""


def _inputs(m: int, k: int, n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed + 7919 * k + n)
    return torch.randn((m, k), generator=g), torch.randn((n, k), generator=g) * 0.05


def _per_channel_int8(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    scale = w.abs().amax(dim=1).clamp(min=1e-8) / 127.0
    return torch.round(w / scale[:, None]).clamp(-127, 127).to(torch.int8), scale


def _total(shapes: Sequence[tuple[int, int, int]], make: Callable[[int, int, int], tuple]) -> dict:
    kern_t = ref_t = 0.0
    for m, k, n in shapes:
        kernel, reference, close = make(m, k, n)
        got, want = kernel(), reference()
        if got.shape != want.shape or not close(got, want):
            err = (got.float() - want.float()).abs().max().item() if got.shape == want.shape else "shape"
            raise WrongResult(f"at M={m}, K={k}, N={n}: max error {err}")
        tk, tr = best_times(kernel, reference)
        kern_t, ref_t = kern_t + tk, ref_t + tr
    return {"ratio": ref_t / max(kern_t, 1e-12)}


def int_mm(shapes: Sequence[tuple[int, int, int]]) -> dict:
    """torch._int_mm vs the exact float32 product of the same int8 codes (must be equal)."""
    fn = getattr(torch, "_int_mm", None)
    if fn is None:
        raise NotImplementedError("torch._int_mm is missing")

    def make(m, k, n):
        g = torch.Generator().manual_seed(k * 31 + n)
        a = torch.randint(-127, 128, (m, k), generator=g, dtype=torch.int8)
        b = torch.randint(-127, 128, (k, n), generator=g, dtype=torch.int8)
        dt = torch.float32 if k <= 1040 else torch.float64
        return (lambda: fn(a, b), lambda: (a.to(dt) @ b.to(dt)).round_().to(torch.int32), torch.equal)

    return _total(shapes, make)


def _weight_int8(shapes, act_dtype: torch.dtype, rtol: float) -> dict:
    fn = getattr(torch, "_weight_int8pack_mm", None)
    if fn is None:
        raise NotImplementedError("torch._weight_int8pack_mm is missing")

    def make(m, k, n):
        x, w = _inputs(m, k, n)
        q, s = _per_channel_int8(w)
        wd = q.float() * s[:, None]
        xa = x.to(act_dtype)

        def close(got, want):
            scale = want.abs().max().clamp(min=1e-6)
            return bool(((got.float() - want).abs().max() / scale) <= rtol)

        return (lambda: fn(xa, q, s.to(act_dtype)), lambda: F.linear(x, wd), close)

    return _total(shapes, make)


def weight_int8pack_mm(shapes: Sequence[tuple[int, int, int]]) -> dict:
    """Weight-only int8 with float32 activations vs float32 F.linear on the dequantized weights."""
    return _weight_int8(shapes, torch.float32, 1e-4)


def weight_int8pack_mm_bf16(shapes: Sequence[tuple[int, int, int]]) -> dict:
    """The same with bf16 activations (bf16 rounding: 2 % of the output's scale allowed)."""
    return _weight_int8(shapes, torch.bfloat16, 2e-2)


def weight_int4pack_mm(shapes: Sequence[tuple[int, int, int]]) -> dict:
    """Weight-only int4 (groups of 32 along K, mbq.kernels.int4) with float32 activations vs float32
    F.linear on the same dequantized weights."""
    from mbq.kernels import int4

    if not int4.available():
        raise NotImplementedError("torch._weight_int4pack_mm_for_cpu is missing")

    def make(m, k, n):
        x, w = _inputs(m, k, n)
        packed, sz, deq = int4.pack(w)

        def close(got, want):
            return bool(((got - want).abs().max() / want.abs().max().clamp(min=1e-6)) <= 1e-4)

        return (lambda: int4.matmul(x, packed, sz, k, n), lambda: F.linear(x, deq), close)

    return _total(shapes, make)


def bf16_linear(shapes: Sequence[tuple[int, int, int]]) -> dict:
    """F.linear in bfloat16 vs float32."""

    def make(m, k, n):
        x, w = _inputs(m, k, n)
        xb, wb = x.to(torch.bfloat16), w.to(torch.bfloat16)

        def close(got, want):
            return bool(((got.float() - want).abs().max() / want.abs().max().clamp(min=1e-6)) <= 2e-2)

        return (lambda: F.linear(xb, wb), lambda: F.linear(x, w), close)

    return _total(shapes, make)
