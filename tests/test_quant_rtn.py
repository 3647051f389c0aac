"""RTN quantization maths against a naive per-element reference, plus its invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mbq.errors import ConfigError
from mbq.quant.methods import dequantize, get_method, qmax_of

RTN = get_method("rtn")


def naive_symmetric(w: torch.Tensor, bits: int, group: int | None) -> torch.Tensor:
    """The study's formula, one element at a time, in float32 (torch scalars, so rounding and
    float32 arithmetic are the same as the vectorised path's)."""
    qmax = qmax_of(bits)
    o, i = w.shape
    g = i if group is None else group
    out = torch.empty_like(w)
    for r in range(o):
        for start in range(0, i, g):
            cols = range(start, min(start + g, i))
            amax = max(abs(float(w[r, k])) for k in cols)
            s = torch.tensor(max(amax, 1e-8), dtype=torch.float32) / qmax
            for k in cols:
                q = torch.round(w[r, k] / s)
                q = min(max(float(q), -qmax), qmax)
                out[r, k] = torch.tensor(q, dtype=torch.float32) * s
    return out


def naive_asymmetric(w: torch.Tensor, bits: int, group: int | None) -> torch.Tensor:
    levels = 2**bits - 1
    o, i = w.shape
    g = i if group is None else group
    out = torch.empty_like(w)
    for r in range(o):
        for start in range(0, i, g):
            cols = range(start, min(start + g, i))
            lo = min(0.0, min(float(w[r, k]) for k in cols))
            hi = max(0.0, max(float(w[r, k]) for k in cols))
            s = torch.tensor(max(hi - lo, 1e-8), dtype=torch.float32) / levels
            z = float(torch.clamp(torch.round(-torch.tensor(lo, dtype=torch.float32) / s), 0, levels))
            for k in cols:
                q = min(max(float(torch.round(w[r, k] / s)) + z, 0), levels)
                out[r, k] = torch.tensor(q - z, dtype=torch.float32) * s
    return out


def fake_quant(w, bits, **opts):
    return dequantize(RTN.quantize(w, bits, opts))


@pytest.mark.parametrize("bits", [2, 3, 4, 8])
@pytest.mark.parametrize("group", [None, 32])
def test_matches_naive_reference(bits, group):
    g = torch.Generator().manual_seed(bits)
    w = torch.randn(5, 70, generator=g)
    w[2] = 0.0  # a zero row
    w[3, :40] = 0.0  # a zero group
    w[4, 3] = 0.5 * (w[4].abs().max() / qmax_of(bits))  # a value exactly on a half step
    assert torch.equal(fake_quant(w, bits, group_size=group), naive_symmetric(w, bits, group))
    assert torch.equal(fake_quant(w, bits, group_size=group, symmetric=False), naive_asymmetric(w, bits, group))


def test_round_half_to_even_and_unused_lowest_level():
    # row max 7 -> s = 1 at 4 bits: 0.5 -> 0, 1.5 -> 2, 2.5 -> 2, -2.5 -> -2; -8 never appears
    w = torch.tensor([[7.0, 0.5, 1.5, 2.5, -2.5, -7.0]])
    qw = RTN.quantize(w, 4, {})
    assert (qw.codes.long() - 7).tolist() == [[7, 0, 2, 2, -2, -7]]
    assert dequantize(qw).tolist() == [[7.0, 0.0, 2.0, 2.0, -2.0, -7.0]]


def test_zero_rows_are_exactly_zero():
    w = torch.zeros(3, 17)
    w[1] = torch.linspace(-1, 1, 17)
    for opts in ({}, {"symmetric": False}, {"group_size": 32}, {"group_size": 32, "symmetric": False}):
        out = fake_quant(w, 3, **opts)
        assert torch.equal(out[0], torch.zeros(17)) and torch.equal(out[2], torch.zeros(17))
        assert (out[0].view(torch.int32) == 0).all()  # +0.0, not -0.0 or denormals
        assert out[1].abs().max() > 0


matrices = st.builds(
    lambda o, i, seed, scale: torch.randn(o, i, generator=torch.Generator().manual_seed(seed)) * scale,
    st.integers(1, 6),
    st.integers(1, 150),
    st.integers(0, 2**31 - 1),
    st.sampled_from([1e-6, 1e-2, 1.0, 300.0]),
)


@settings(max_examples=60, deadline=None)
@given(w=matrices, bits=st.integers(2, 8), group=st.sampled_from([None, 32, 64, 128]), sym=st.booleans())
def test_invariants(w, bits, group, sym):
    opts = {"group_size": group, "symmetric": sym}
    qw = RTN.quantize(w, bits, opts)
    out = dequantize(qw)
    o, i = w.shape
    gsz = i if group is None else group
    ng = 1 if group is None else math.ceil(i / group)
    assert qw.scales.shape == (o, ng)
    s = qw.scales.repeat_interleave(gsz, dim=1)[:, :i]
    # error within half a step (float32 slack: a few ulps of the values involved)
    slack = 4 * torch.finfo(torch.float32).eps * (w.abs() + s * (2**bits))
    assert ((w - out).abs() <= s / 2 + slack).all()
    # codes in range; symmetric never uses the lowest level
    hi = 2 * qmax_of(bits) if sym else 2**bits - 1
    assert int(qw.codes.max()) <= hi
    # at most 2*qmax+1 (symmetric) / 2^b (asymmetric) distinct levels per row and group
    for r in range(o):
        for start in range(0, i, gsz):
            n = torch.unique(out[r, start : start + gsz]).numel()
            assert n <= (2 * qmax_of(bits) + 1 if sym else 2**bits)
    # idempotence: quantizing the dequantized weight gives the same codes and (to an ulp) the same values
    again = RTN.quantize(out, bits, opts)
    assert torch.equal(again.codes, qw.codes)
    assert torch.allclose(dequantize(again), out, rtol=4e-7, atol=0)


def test_levels_are_reached_for_int4():
    w = torch.linspace(-1, 1, 1001).reshape(1, -1)
    out = fake_quant(w, 4)
    assert torch.unique(out).numel() == 15  # INT4 has 15 levels, -8 unused
    # asymmetric min-max uses all 16 codes on a skewed range (lo = -1, hi = 3: s = 4/15, zero = 4)
    w = torch.linspace(-1, 3, 1001).reshape(1, -1)
    qw = RTN.quantize(w, 4, {"symmetric": False})
    assert int(qw.zeros) == 4 and torch.unique(qw.codes).numel() == 16


@pytest.mark.parametrize("bad", [{"group_size": 48}, {"group_size": True}, {"symmetric": "yes"}, {"foo": 1}])
def test_bad_options(bad):
    with pytest.raises(ConfigError):
        RTN.canonical_options(bad)


@pytest.mark.parametrize("bits", [1, 9, 16])
def test_bad_bits(bits):
    with pytest.raises(ConfigError):
        RTN.quantize(torch.ones(2, 2), bits, {})


def test_unknown_method_lists_valid():
    from mbq.errors import UnknownNameError

    with pytest.raises(UnknownNameError, match="rtn"):
        get_method("gptq-please")


def test_numpy_free_of_python_element_loops_on_large_input():
    # not a timing assert: only that a realistic layer goes through the vectorised path intact
    w = torch.from_numpy(np.random.default_rng(0).standard_normal((1536, 384)).astype(np.float32))
    qw = RTN.quantize(w, 3, {"group_size": 128})
    assert qw.codes.shape == (1536, 384) and qw.codes.dtype == torch.uint8
