"""Bit packing: exact format against a naive bit-stream reference, round trips for every width."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mbq.errors import IntegrityError
from mbq.quant.pack import pack_codes, packed_nbytes, unpack_codes


def naive_pack(codes: list[int], bits: int) -> bytes:
    stream = []
    for c in codes:
        stream += [(c >> k) & 1 for k in range(bits)]  # least significant bit first
    out = bytearray((len(stream) + 7) // 8)
    for j, bit in enumerate(stream):
        out[j // 8] |= bit << (j % 8)
    return bytes(out)


@pytest.mark.parametrize("bits", range(1, 9))
@pytest.mark.parametrize("n", [0, 1, 3, 7, 8, 9, 17, 64, 101])
def test_format_matches_naive_stream(bits, n):
    codes = np.random.default_rng(bits * 1000 + n).integers(0, 2**bits, n)
    packed = pack_codes(codes, bits)
    assert packed.dtype == np.uint8 and packed.size == packed_nbytes(n, bits) == (n * bits + 7) // 8
    assert packed.tobytes() == naive_pack(codes.tolist(), bits)


@st.composite
def code_arrays(draw):
    bits = draw(st.integers(2, 8))
    rows = draw(st.integers(1, 13))  # rows not a multiple of 8, a single row, ...
    cols = draw(st.sampled_from([1, 2, 3, 5, 7, 8, 9, 31, 33, 100]))  # ... and a single column
    arr = draw(arrays(np.uint8, (rows, cols), elements=st.integers(0, 2**bits - 1)))
    return bits, arr


@settings(max_examples=150, deadline=None)
@given(code_arrays())
def test_round_trip_every_width(case):
    bits, arr = case
    packed = pack_codes(arr, bits)
    assert packed.size == packed_nbytes(arr.size, bits)
    back = unpack_codes(packed, bits, arr.size).reshape(arr.shape)
    assert np.array_equal(back, arr)


@pytest.mark.parametrize("bits", [3, 5, 6, 7])
def test_extreme_codes_round_trip(bits):
    arr = np.array([0, 2**bits - 1] * 13 + [2**bits - 1], dtype=np.uint8)
    assert np.array_equal(unpack_codes(pack_codes(arr, bits), bits, arr.size), arr)


def test_out_of_range_codes_rejected():
    with pytest.raises(ValueError):
        pack_codes(np.array([8]), 3)


def test_wrong_byte_count_is_integrity_error():
    packed = pack_codes(np.arange(10) % 8, 3)
    with pytest.raises(IntegrityError):
        unpack_codes(packed[:-1], 3, 10)


@settings(max_examples=80, deadline=None)
@given(code_arrays(), st.sampled_from([0.0, 1.0, 3.0, 127.0]))
def test_unpack_levels_matches_codes(case, offset):
    from mbq.quant.pack import unpack_levels

    bits, arr = case
    lv = unpack_levels(pack_codes(arr, bits), bits, arr.size, offset)
    assert lv.dtype == np.float32
    assert np.array_equal(lv, arr.reshape(-1).astype(np.float32) - np.float32(offset))
