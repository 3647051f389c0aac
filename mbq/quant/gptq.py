"""GPTQ (Frantar et al. 2022, "GPTQ: Accurate Post-Training Quantization for Generative Pre-trained
Transformers"), written from the paper for mbq's layer sizes; registered as the method `gptq`.

Per layer, with H = sum x x^T over the layer's calibration inputs (`calib.LayerStats`): damp H by
`damp` x mean(diag H) on the diagonal, take the upper Cholesky factor U of H^-1, and quantize the
columns of W one at a time (in the order of decreasing diag H with `act_order`), spreading each
column's rounding error over the columns not yet quantized: W[:, j>i] -= (w_i - q_i) / U[i,i] * U[i, j>i].
This minimises the layer's output error on the calibration data far better than rounding each weight
to nearest. The quantizer is RTN's, so the result is the same affine code form (mbq.quant.methods)
and packs, loads and counts in size exactly like RTN:
- symmetric per channel: each row's scale is RTN's (max|W| / qmax of the original row);
- per group: a group's scale (and zero point) is computed from the error-updated weights when its
  first column is reached (the paper's lazy grouping); with act_order the group scales are fixed
  from the original weights first ("static groups"), so every stored group is still a run of
  consecutive input columns.
Input features never seen in the calibration data (diag H = 0) get H[i,i] = 1: they are rounded to
nearest and pass no error on.

The model-level driver (sequential over the layers, each layer's statistics taken with the layers
before it already quantized) is `mbq.quant.calibrated`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from mbq.errors import ConfigError
from mbq.quant.calib import LayerStats
from mbq.quant.methods import QuantizedWeight, SCALE_EPS, n_groups, qmax_of


def scale_zero(block: torch.Tensor, bits: int, symmetric: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """RTN's scale (and zero point) of each row of block (O, g): (O,) float32 and (O,) or None."""
    b = block.to(torch.float32)
    if symmetric:
        return torch.clamp(b.abs().amax(dim=1), min=SCALE_EPS) / qmax_of(bits), None
    levels = 2**bits - 1
    lo = torch.clamp(b.amin(dim=1), max=0.0)
    hi = torch.clamp(b.amax(dim=1), min=0.0)
    s = torch.clamp(hi - lo, min=SCALE_EPS) / levels
    return s, torch.clamp(torch.round(-lo / s), 0, levels)


def quantize_column(w: torch.Tensor, scale: torch.Tensor, zero: torch.Tensor | None, bits: int):
    """RTN's rounding of one column w (O,) under per-row scale/zero: (codes (O,) float, dequantized (O,))."""
    s = scale.to(w.dtype)
    if zero is None:
        qmax = qmax_of(bits)
        q = torch.clamp(torch.round(w / s), -qmax, qmax)
        return q + qmax, q * s
    z = zero.to(w.dtype)
    q = torch.clamp(torch.round(w / s) + z, 0, 2**bits - 1)
    return q, (q - z) * s


def gptq_quantize(
    weight: torch.Tensor, stats: LayerStats, bits: int, *, group_size: int | None = None,
    symmetric: bool = True, damp: float = 0.01, act_order: bool = False,
) -> QuantizedWeight:
    """GPTQ of one weight (O, I) given its input statistics; see the module docstring."""
    w0 = weight.detach().to(device=stats.H.device, dtype=torch.float32)  # with its statistics, on the CPU
    o, i = w0.shape
    if stats.H.shape != (i, i):
        raise ConfigError(f"gptq: calibration statistics are {tuple(stats.H.shape)}, weight has {i} inputs")
    H = stats.H.clone()
    dead = torch.diagonal(H) == 0
    H[dead, dead] = 1.0
    perm = torch.argsort(torch.diagonal(H), descending=True, stable=True) if act_order else torch.arange(i, device=H.device)
    W = w0.to(torch.float64)[:, perm].clone()
    H = H[perm][:, perm]
    H += damp * torch.diagonal(H).mean() * torch.eye(i, dtype=torch.float64, device=H.device)
    L = torch.linalg.cholesky(H)
    U = torch.linalg.cholesky(torch.cholesky_inverse(L), upper=True)
    ng = n_groups(i, group_size)
    scales = torch.empty((o, ng), dtype=torch.float32, device=H.device)
    zeros = None if symmetric else torch.empty((o, ng), dtype=torch.float32, device=H.device)
    fixed = group_size is None or act_order
    if fixed:
        for g in range(ng):
            lo = 0 if group_size is None else g * group_size
            hi = i if group_size is None else min(i, lo + group_size)
            s, z = scale_zero(w0[:, lo:hi], bits, symmetric)
            scales[:, g] = s
            if zeros is not None:
                zeros[:, g] = z
    codes = torch.empty((o, i), dtype=torch.float64, device=H.device)
    for c in range(i):
        col = int(perm[c])  # original column index
        g = 0 if group_size is None else col // group_size
        if not fixed and col % group_size == 0:
            hi = min(i, col + group_size)  # no act_order: perm is the identity, columns c.. are the group
            s, z = scale_zero(W[:, c : c + (hi - col)], bits, symmetric)
            scales[:, g] = s
            if zeros is not None:
                zeros[:, g] = z
        zg = None if zeros is None else zeros[:, g].to(torch.float64)
        q, deq = quantize_column(W[:, c], scales[:, g].to(torch.float64), zg, bits)
        codes[:, col] = q
        err = (W[:, c] - deq) / U[c, c]
        if c + 1 < i:
            W[:, c + 1 :] -= err[:, None] * U[c, c + 1 :][None, :]
    return QuantizedWeight(
        codes=codes.to(torch.uint8).contiguous(), scales=scales.contiguous(),
        zeros=None if zeros is None else zeros.to(torch.uint8).contiguous(), bits=bits, group_size=group_size,
    )


class GPTQ:
    """GPTQ with calibration data from planning-like inputs (see mbq.quant.calib)."""

    name = "gptq"
    calibrated = True
    defaults: dict[str, Any] = {"group_size": None, "symmetric": True, "damp": 0.01, "act_order": False,
                                "calib_episodes": 8, "calib_seed": 0}

    def canonical_options(self, options: Mapping[str, Any]) -> dict[str, Any]:
        from mbq.quant.calibrated import check_common  # noqa: PLC0415

        out = check_common(self.name, self.defaults, options)
        d = out["damp"]
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not 0 < float(d) <= 1:
            raise ConfigError(f"gptq: damp must be a number in (0, 1], not {d!r}")
        out["damp"] = float(d)
        if not isinstance(out["act_order"], bool):
            raise ConfigError(f"gptq: act_order must be true or false, not {out['act_order']!r}")
        return out

    def quantize(self, weight: torch.Tensor, bits: int, options: Mapping[str, Any], *, calib: Any = None) -> QuantizedWeight:
        """One layer; calib: its LayerStats (required)."""
        if not isinstance(calib, LayerStats):
            raise ConfigError("gptq needs the layer's calibration statistics (quantize a whole model instead)")
        o = self.canonical_options(options)
        return gptq_quantize(weight, calib, bits, group_size=o["group_size"], symmetric=o["symmetric"],
                             damp=o["damp"], act_order=o["act_order"])

    def quantize_model(self, model: Any, resolved: Any) -> Any:
        from mbq.quant.calibrated import quantize_sequential  # noqa: PLC0415

        return quantize_sequential(model, resolved, self)
