"""Weight quantization methods, registered by name.

Every method turns one Linear weight (O, I) into the same affine code form,
    W~[o, k] = (code[o, k] - zero[o, g(k)]) * scale[o, g(k)],   g(k) = k // group_size,
with unsigned integer codes in [0, 2^b - 1]. That one form is what `pack.py` stores and what
`dequantize` inverts, so a later method (GPTQ, AWQ, HQQ, ...) plugs in by registering an object with
`canonical_options` and `quantize`; storage, loading and size accounting need no change. Methods that
need calibration data receive it through the `calib` argument (RTN ignores it).

`rtn` (the default and the study's method): round to nearest,
- symmetric (default): qmax = 2^(b-1) - 1, s = max(max|W|, 1e-8) / qmax, q = clip(round(W / s), -qmax, qmax),
  round half to even (torch.round); the level -2^(b-1) is never used; code = q + qmax, zero = qmax.
- asymmetric min-max (option symmetric = false): lo = min(min W, 0), hi = max(max W, 0) (so that 0 is
  exactly representable, as GPTQ's quantizer does), s = max(hi - lo, 1e-8) / (2^b - 1),
  zero = round(-lo / s), code = clip(round(W / s) + zero, 0, 2^b - 1).
- per output channel (group_size = None, the study's setting) or per group of 32/64/128 consecutive
  input columns (the last group of a row may be shorter; it is padded with zeros, which changes
  neither max|W| nor [lo, hi]).
A zero row (or group) dequantizes to exactly 0 in both modes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from mbq.errors import ConfigError, UnknownNameError

INT_BITS: tuple[int, ...] = (2, 3, 4, 5, 6, 7, 8)
GROUP_SIZES: tuple[int, ...] = (32, 64, 128)
SCALE_EPS = 1e-8


@dataclass(frozen=True, eq=False)
class QuantizedWeight:
    """One quantized Linear weight in affine code form.

    codes: (O, I) uint8, values in [0, 2^bits - 1]; scales: (O, G) float32; zeros: (O, G) uint8
    (asymmetric) or None (symmetric: the zero point is qmax everywhere); G = 1 per channel, else
    ceil(I / group_size).
    """

    codes: torch.Tensor
    scales: torch.Tensor
    zeros: torch.Tensor | None
    bits: int
    group_size: int | None

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.codes.shape)  # type: ignore[return-value]

    @property
    def symmetric(self) -> bool:
        return self.zeros is None


class Method(Protocol):
    """What a quantization method provides. See the module docstring for the code form."""

    name: str

    def canonical_options(self, options: Mapping[str, Any]) -> dict[str, Any]:
        """Validate options, fill in defaults; the result is part of a variant's identity
        (`identity_options`: options added later are left out while they hold their default)."""

    def quantize(
        self, weight: torch.Tensor, bits: int, options: Mapping[str, Any], *, calib: Any = None
    ) -> QuantizedWeight:
        """weight (O, I) float -> QuantizedWeight with `bits`-bit codes."""


def identity_options(method: Method, options: Mapping[str, Any]) -> dict[str, Any]:
    """The canonical options that make up a variant's identity under `method`.

    A method that gains an option after it shipped lists it in its `added_later` (a tuple of option
    names, default none) and keeps its `defaults` entry: while the option holds that default it is left
    out, so every variant stored before keeps its content hash; a variant that sets it gets a new one.
    (The same rule as a budget's `_ADDED_LATER` settings in mbq.plan.budgets.)
    """
    later = getattr(method, "added_later", ())
    defaults = getattr(method, "defaults", {})
    return {k: v for k, v in options.items() if not (k in later and k in defaults and v == defaults[k])}


def qmax_of(bits: int) -> int:
    """Largest symmetric level 2^(b-1) - 1 (7 for INT4)."""
    return 2 ** (bits - 1) - 1


def n_groups(in_features: int, group_size: int | None) -> int:
    """Scale groups per row: 1 per channel, else ceil(I / group_size)."""
    return 1 if group_size is None else math.ceil(in_features / group_size)


def _grouped(w: torch.Tensor, group_size: int | None) -> torch.Tensor:
    """(O, I) -> (O, G, g) view, zero-padding the last group."""
    o, i = w.shape
    if group_size is None:
        return w.reshape(o, 1, i)
    g = n_groups(i, group_size)
    pad = g * group_size - i
    if pad:
        w = torch.nn.functional.pad(w, (0, pad))
    return w.reshape(o, g, group_size)


def dequantize(qw: QuantizedWeight) -> torch.Tensor:
    """QuantizedWeight -> (O, I) float32 weight. The one inverse shared by memory and disk paths."""
    levels = qw.codes.to(torch.float32)
    if qw.zeros is None:
        levels.sub_(float(qmax_of(qw.bits)))
    return apply_affine(levels, qw.scales, qw.zeros, qw.group_size)


def apply_affine(
    levels: torch.Tensor, scales: torch.Tensor, zeros: torch.Tensor | None, group_size: int | None
) -> torch.Tensor:
    """(levels - zero) * scale, in place where possible.

    levels: (O, I) float32 holding code - qmax (symmetric) or the raw code (asymmetric, zeros given);
    small integers, so exact in float32 however they were computed. scales/zeros: (O, G).
    The artifact loader computes levels straight from packed bytes and calls this too, which is why
    loaded weights are bit-identical to `dequantize`. On CPU the arithmetic runs in numpy: one IEEE
    float32 subtract and multiply per element, exactly as torch would round them, but without
    torch's OpenMP barriers, which stall badly when the CPU is oversubscribed.
    """
    o, i = levels.shape
    if levels.device.type != "cpu":
        wg = _grouped(levels, group_size)
        if zeros is not None:
            wg.sub_(zeros.to(levels.device, torch.float32).unsqueeze(-1))
        wg.mul_(scales.to(levels.device, torch.float32).unsqueeze(-1))
        w = wg.reshape(o, -1)
        return w if w.shape[1] == i else w[:, :i].contiguous()
    lv = levels.contiguous().numpy()
    if group_size is None:
        wg = lv.reshape(o, 1, i)
    else:
        g = n_groups(i, group_size)
        wg = np.zeros((o, g * group_size), dtype=np.float32)
        wg[:, :i] = lv
        wg = wg.reshape(o, g, group_size)
    if zeros is not None:
        np.subtract(wg, zeros.numpy().astype(np.float32)[..., None], out=wg)
    np.multiply(wg, scales.to(torch.float32).numpy()[..., None], out=wg)
    w = wg.reshape(o, -1)
    return torch.from_numpy(w if w.shape[1] == i else np.ascontiguousarray(w[:, :i]))


class RTN:
    """Round to nearest; symmetric per output channel by default (the study's method)."""

    name = "rtn"
    defaults: dict[str, Any] = {"group_size": None, "symmetric": True}
    added_later: tuple[str, ...] = ()  # options added after release (see `identity_options`)

    def canonical_options(self, options: Mapping[str, Any]) -> dict[str, Any]:
        unknown = sorted(set(options) - set(self.defaults))
        if unknown:
            raise ConfigError(
                f"unknown option(s) {', '.join(unknown)} for method 'rtn'; valid: {', '.join(self.defaults)}"
            )
        out = {**self.defaults, **dict(options)}
        gs = out["group_size"]
        if gs is not None and (isinstance(gs, bool) or not isinstance(gs, int) or gs not in GROUP_SIZES):
            raise ConfigError(
                f"group_size {gs!r} is not valid; valid: {', '.join(map(str, GROUP_SIZES))} "
                "or none (per output channel)"
            )
        if not isinstance(out["symmetric"], bool):
            raise ConfigError(f"symmetric must be true or false, not {out['symmetric']!r}")
        return out

    def quantize(
        self, weight: torch.Tensor, bits: int, options: Mapping[str, Any], *, calib: Any = None
    ) -> QuantizedWeight:
        if bits not in INT_BITS:
            raise ConfigError(f"rtn cannot quantize to {bits} bits; valid: {', '.join(map(str, INT_BITS))}")
        if weight.dim() != 2:
            raise ConfigError(f"rtn expects a 2-d weight, got shape {tuple(weight.shape)}")
        opts = self.canonical_options(options)
        gs = opts["group_size"]
        w = weight.detach().to(torch.float32)
        o, i = w.shape
        wg = _grouped(w, gs)
        if opts["symmetric"]:
            qmax = qmax_of(bits)
            scale = torch.clamp(wg.abs().amax(dim=-1), min=SCALE_EPS) / qmax
            q = torch.clamp(torch.round(wg / scale.unsqueeze(-1)), -qmax, qmax)
            codes = (q + qmax).to(torch.uint8)
            zeros = None
        else:
            levels = 2**bits - 1
            lo = torch.clamp(wg.amin(dim=-1), max=0.0)
            hi = torch.clamp(wg.amax(dim=-1), min=0.0)
            scale = torch.clamp(hi - lo, min=SCALE_EPS) / levels
            zero = torch.clamp(torch.round(-lo / scale), 0, levels)
            q = torch.clamp(torch.round(wg / scale.unsqueeze(-1)) + zero.unsqueeze(-1), 0, levels)
            codes = q.to(torch.uint8)
            zeros = zero.to(torch.uint8)
        codes = codes.reshape(o, -1)[:, :i].contiguous()
        return QuantizedWeight(codes=codes, scales=scale.contiguous(), zeros=zeros, bits=bits, group_size=gs)


METHODS: dict[str, Method] = {}


def register_method(method: Method) -> Method:
    """Add a method to the registry (later GPTQ/AWQ/HQQ/w8a8 entries call this)."""
    METHODS[method.name] = method
    return method


def get_method(name: str) -> Method:
    """The registered method `name`; UnknownNameError lists the valid ones."""
    try:
        return METHODS[name]
    except (KeyError, TypeError):
        raise UnknownNameError("quantization method", str(name), sorted(METHODS)) from None


register_method(RTN())
