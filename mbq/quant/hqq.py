"""HQQ (Badri & Shaji 2023, "Half-Quadratic Quantization of Large Machine Learning Models"), written
from the paper; registered as the method `hqq`. Calibration-free.

HQQ minimises the l_p (p < 1) norm of the weight error, phi(W - W~) = sum |W - W~|^p, which rewards
fitting most weights very closely and lets a few outliers go, by half-quadratic splitting with an
auxiliary error variable W_e:
    W_e <- shrink_p(W - W~, beta)      generalised soft-thresholding:
           sign(v) * relu(|v| - |v|^(p-1) / beta)
    then a closed-form least-squares update of the quantizer's parameters towards W - W_e,
    beta <- kappa * beta,
for `iters` iterations, starting from RTN's parameters.

How it fits mbq's packing and size convention: HQQ is usually run with a float zero point and a
fixed scale; mbq's code form has either no zero point (symmetric) or an integer one stored at b
bits. So:
- symmetric (the default, as the study's RTN): the zero point stays qmax and the update is the
  scale's, s = <W - W_e, l> / <l, l> per row (or group), l the current integer levels;
- asymmetric: the paper's zero-point update z = mean(W_q - (W - W_e) / s), rounded to the integer
  grid [0, 2^b - 1] mbq stores, then the scale's least-squares update for that zero point.
Each iterate is accepted per row (group) only if it does not increase phi (the reference
implementation stops at the first increase instead), so the objective is non-increasing and the
result is never worse than RTN under phi. Codes, scales and zero points are RTN's form: same packing,
same size (a symmetric HQQ layer costs exactly what an RTN layer does).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from mbq.errors import ConfigError
from mbq.quant.methods import GROUP_SIZES, INT_BITS, QuantizedWeight, SCALE_EPS, _grouped, qmax_of


@dataclass(frozen=True, eq=False)
class HQQResult:
    """qweight: the result; objective: phi summed over the weight after RTN's start and after each
    iteration (non-increasing)."""

    qweight: QuantizedWeight
    objective: tuple[float, ...]


def shrink_lp(v: torch.Tensor, beta: float, p: float) -> torch.Tensor:
    """Generalised soft-thresholding, the proximal step of |.|^p / beta."""
    a = v.abs()
    return torch.sign(v) * torch.relu(a - torch.clamp(a, min=1e-12).pow(p - 1) / beta)


def _levels(wg: torch.Tensor, s: torch.Tensor, z: torch.Tensor | None, bits: int) -> torch.Tensor:
    """Integer levels (code - zero) of wg (O, G, g) under scale s and zero z (O, G)."""
    if z is None:
        qmax = qmax_of(bits)
        return torch.clamp(torch.round(wg / s[..., None]), -qmax, qmax)
    q = torch.clamp(torch.round(wg / s[..., None]) + z[..., None], 0, 2**bits - 1)
    return q - z[..., None]


def _phi(wg: torch.Tensor, s: torch.Tensor, z: torch.Tensor | None, bits: int, p: float, mask: torch.Tensor) -> torch.Tensor:
    err = (wg - _levels(wg, s, z, bits) * s[..., None]).abs().pow(p) * mask
    return err.sum(dim=-1)  # (O, G)


def hqq_quantize(weight: torch.Tensor, bits: int, *, group_size: int | None = None, symmetric: bool = True,
                 iters: int = 20, p: float = 0.7, beta: float = 10.0, kappa: float = 1.01) -> HQQResult:
    """HQQ of one weight (O, I); see the module docstring."""
    w = weight.detach().to(torch.float32)
    o, i = w.shape
    wg = _grouped(w, group_size)
    mask = _grouped(torch.ones_like(w), group_size)  # padding of the last group does not count
    if symmetric:
        s = torch.clamp(wg.abs().amax(dim=-1), min=SCALE_EPS) / qmax_of(bits)
        z = None
    else:
        levels = 2**bits - 1
        lo = torch.clamp(wg.amin(dim=-1), max=0.0)
        hi = torch.clamp(wg.amax(dim=-1), min=0.0)
        s = torch.clamp(hi - lo, min=SCALE_EPS) / levels
        z = torch.clamp(torch.round(-lo / s), 0, levels)
    best = _phi(wg, s, z, bits, p, mask)
    trace = [float(best.sum())]
    b = beta
    for _ in range(iters):
        lv = _levels(wg, s, z, bits)
        we = shrink_lp(wg - lv * s[..., None], b, p) * mask
        target = wg - we
        z_new = z
        if z is not None:
            q = lv + z[..., None]
            z_new = torch.clamp(torch.round(((q - target / s[..., None]) * mask).sum(-1) / mask.sum(-1)), 0, 2**bits - 1)
            lv = q - z_new[..., None]
        den = (lv * lv * mask).sum(-1)
        s_new = torch.where(den > 0, (target * lv * mask).sum(-1) / torch.clamp(den, min=1e-30), s)
        s_new = torch.clamp(s_new, min=SCALE_EPS)
        cand = _phi(wg, s_new, z_new, bits, p, mask)
        ok = cand <= best
        s = torch.where(ok, s_new, s)
        if z is not None:
            z = torch.where(ok, z_new, z)
        best = torch.where(ok, cand, best)
        trace.append(float(best.sum()))
        b *= kappa
    lv = _levels(wg, s, z, bits)
    codes = lv + (qmax_of(bits) if z is None else z[..., None])
    codes = codes.reshape(o, -1)[:, :i].to(torch.uint8).contiguous()
    qw = QuantizedWeight(codes=codes, scales=s.to(torch.float32).contiguous(),
                         zeros=None if z is None else z.to(torch.uint8).contiguous(), bits=bits, group_size=group_size)
    return HQQResult(qweight=qw, objective=tuple(trace))


class HQQ:
    """Half-quadratic quantization; calibration-free (see the module docstring)."""

    name = "hqq"
    defaults: dict[str, Any] = {"group_size": None, "symmetric": True, "iters": 20, "p": 0.7, "beta": 10.0,
                                "kappa": 1.01}

    def canonical_options(self, options: Mapping[str, Any]) -> dict[str, Any]:
        unknown = sorted(set(options) - set(self.defaults))
        if unknown:
            raise ConfigError(f"unknown option(s) {', '.join(unknown)} for method 'hqq'; valid: {', '.join(self.defaults)}")
        out = {**self.defaults, **dict(options)}
        gs = out["group_size"]
        if gs is not None and (isinstance(gs, bool) or not isinstance(gs, int) or gs not in GROUP_SIZES):
            raise ConfigError(f"group_size {gs!r} is not valid; valid: {', '.join(map(str, GROUP_SIZES))} or none")
        if not isinstance(out["symmetric"], bool):
            raise ConfigError(f"symmetric must be true or false, not {out['symmetric']!r}")
        it = out["iters"]
        if isinstance(it, bool) or not isinstance(it, int) or not 0 <= it <= 1000:
            raise ConfigError(f"hqq: iters must be an integer in 0..1000, not {it!r}")
        for k, lo, hi in (("p", 0.0, 1.0), ("beta", 0.0, 1e6), ("kappa", 1.0, 10.0)):
            v = out[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo < float(v) <= hi:
                raise ConfigError(f"hqq: {k} must be a number in ({lo}, {hi}], not {v!r}")
            out[k] = float(v)
        return out

    def quantize(self, weight: torch.Tensor, bits: int, options: Mapping[str, Any], *, calib: Any = None) -> QuantizedWeight:
        if bits not in INT_BITS:
            raise ConfigError(f"hqq cannot quantize to {bits} bits; valid: {', '.join(map(str, INT_BITS))}")
        o = self.canonical_options(options)
        return hqq_quantize(weight, bits, group_size=o["group_size"], symmetric=o["symmetric"], iters=o["iters"],
                            p=o["p"], beta=o["beta"], kappa=o["kappa"]).qweight
