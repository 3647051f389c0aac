"""Probe functions for tests/test_kernels.py that really crash the probe's child process."""

from __future__ import annotations

import ctypes
import os


def segfault(shapes):
    """Dereference address 0: the child dies of SIGSEGV, as _weight_int8pack_mm does on AVX2 at K = 404."""
    ctypes.string_at(0)
    return {"ratio": 1.0}  # never reached


def abort(shapes):
    os.abort()


def fast(shapes):
    return {"ratio": 2.0}
