"""Tight bit packing of unsigned integer codes, for every width 1..8.

Format: code i occupies bits [i*b, (i+1)*b) of a little-endian bit stream (least significant bit
first), stored as ceil(n*b/8) bytes; the unused high bits of the last byte are zero.
Vectorised: eight codes of b bits fill exactly b bytes, so the stream is viewed as an (m, 8) code
matrix against an (m, b) byte matrix and moved column by column (8 column operations over m rows,
each code column touching at most two byte columns). No Python loop over elements.
"""

from __future__ import annotations

import numpy as np

from mbq.errors import IntegrityError


def packed_nbytes(n: int, bits: int) -> int:
    """Bytes of n packed codes of `bits` bits: ceil(n * bits / 8)."""
    return (n * bits + 7) // 8


def _check_bits(bits: int) -> None:
    if not 1 <= bits <= 8:
        raise ValueError(f"bits must be 1..8, got {bits}")


def pack_codes(codes: np.ndarray, bits: int) -> np.ndarray:
    """codes: any-shape integer array with values in [0, 2^bits) -> 1-d uint8 array of
    packed_nbytes(codes.size, bits) bytes. Out-of-range values raise ValueError (an upstream bug)."""
    _check_bits(bits)
    flat = np.ascontiguousarray(codes).reshape(-1)
    n = flat.size
    if n and (int(flat.min()) < 0 or int(flat.max()) >= (1 << bits)):
        raise ValueError(f"codes outside [0, {1 << bits}) for {bits}-bit packing")
    if bits == 8:
        return flat.astype(np.uint8, copy=True)
    m = -(-n // 8)
    c = np.zeros(m * 8, dtype=np.uint8)
    c[:n] = flat
    c = c.reshape(m, 8)
    out = np.zeros((m, bits), dtype=np.uint8)
    for j in range(8):  # 8 column passes, not a loop over elements
        lo, sh = divmod(j * bits, 8)
        if sh + bits <= 8:
            out[:, lo] |= c[:, j] << np.uint8(sh)
        else:
            v = c[:, j].astype(np.uint16) << np.uint16(sh)
            out[:, lo] |= (v & 0xFF).astype(np.uint8)
            out[:, lo + 1] |= (v >> 8).astype(np.uint8)
    return out.reshape(-1)[: packed_nbytes(n, bits)].copy()


def unpack_codes(packed: np.ndarray, bits: int, n: int) -> np.ndarray:
    """Inverse of pack_codes: 1-d uint8 bytes -> 1-d uint8 array of n codes.

    Raises IntegrityError when the byte count does not match n codes of `bits` bits.
    """
    _check_bits(bits)
    packed = np.ascontiguousarray(packed).reshape(-1)
    if packed.dtype != np.uint8:
        raise IntegrityError(f"packed codes must be uint8, not {packed.dtype}")
    if packed.size != packed_nbytes(n, bits):
        raise IntegrityError(
            f"packed codes have {packed.size} bytes, expected {packed_nbytes(n, bits)} for {n} x {bits}-bit codes"
        )
    if bits == 8:
        return packed.copy()
    m = -(-n // 8)
    b = np.zeros(m * bits, dtype=np.uint8)
    b[: packed.size] = packed
    b = b.reshape(m, bits)
    mask = np.uint8((1 << bits) - 1)
    out = np.empty((m, 8), dtype=np.uint8)
    for j in range(8):
        lo, sh = divmod(j * bits, 8)
        if sh + bits <= 8:
            out[:, j] = (b[:, lo] >> np.uint8(sh)) & mask
        else:
            v = b[:, lo].astype(np.uint16) | (b[:, lo + 1].astype(np.uint16) << np.uint16(8))
            out[:, j] = (v >> np.uint16(sh)).astype(np.uint8) & mask
    return out.reshape(-1)[:n]


_LUTS: dict[tuple[int, float], np.ndarray] = {}


def _byte_lut(bits: int, offset: float) -> np.ndarray:
    """(256, 8 // bits) float32: the codes packed in each possible byte, minus offset."""
    key = (bits, offset)
    if key not in _LUTS:
        b = np.arange(256)
        cols = [(b >> (j * bits)) & ((1 << bits) - 1) for j in range(8 // bits)]
        _LUTS[key] = np.stack(cols, axis=1).astype(np.float32) - np.float32(offset)
    return _LUTS[key]


def unpack_levels(packed: np.ndarray, bits: int, n: int, offset: float = 0.0) -> np.ndarray:
    """Packed bytes -> 1-d float32 array of the n values code - offset (exact small integers).

    The fast path of loading: for widths dividing 8 one table lookup per byte yields 8 // bits values
    directly; other widths unpack the codes first, then look them up.
    """
    _check_bits(bits)
    packed = np.ascontiguousarray(packed).reshape(-1)
    if packed.dtype != np.uint8 or packed.size != packed_nbytes(n, bits):
        raise IntegrityError(
            f"packed codes have {packed.size} {packed.dtype} bytes, expected {packed_nbytes(n, bits)} uint8 "
            f"for {n} x {bits}-bit codes"
        )
    if 8 % bits == 0:
        return np.take(_byte_lut(bits, offset), packed, axis=0).reshape(-1)[:n]
    lut = np.arange(1 << bits, dtype=np.float32) - np.float32(offset)
    return np.take(lut, unpack_codes(packed, bits, n))
