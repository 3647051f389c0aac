"""OMSE (Choukroun et al. 2019, "Low-bit Quantization of Neural Networks for Efficient Inference"):
clipping ranges chosen to minimise the quantization mean squared error, rather than min-max ranges;
registered as the method `omse` (name suffix `_omse`).

- weights: per output row, the clipping ratio r of its max |w| (or of [lo, hi] when asymmetric) on the
  geometric grid 1, 0.05^(1/grid), ..., 0.05 (`clip_ratios`) that minimises the row's squared error sum_k (w - Q_r(w))^2 (with
  per-group scales, one ratio per row for all its groups). r = 1 is RTN, so the error is never above
  RTN's. No calibration data is needed: the MSE is the weight's own.
- activations (layers with an activation width): per layer, the ratio on the same grid that minimises
  sum ||x - Q_r(x)||^2 over the layer's inputs on the calibration data of the variant's activation
  recipe (`act_options` calib_episodes, calib_seed: mbq.quant.activations.calibrate_activations), the
  range being r x (each token's, each example's or the static max |x|). r = 1 is min-max.
The paper solves for the range per tensor; a fine grid search reaches the same minimiser to within
the grid's step, and is exact about what it minimises.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from mbq.errors import ConfigError
from mbq.quant.methods import GROUP_SIZES, INT_BITS, QuantizedWeight, dequantize

DEFAULT_GRID = 40
LOWEST_RATIO = 0.05


def clip_ratios(grid: int) -> tuple[float, ...]:
    """1, 0.05^(1/grid), ..., 0.05: the candidate clipping ratios (grid + 1 of them, geometric, so
    that a heavy-tailed tensor's optimum far below its max is within reach as well as a light one's
    just below 1)."""
    return tuple(LOWEST_RATIO ** (k / grid) for k in range(grid + 1))


def omse_quantize(weight: torch.Tensor, bits: int, *, group_size: int | None = None, symmetric: bool = True,
                  grid: int = DEFAULT_GRID) -> QuantizedWeight:
    """The weight (O, I) quantized with each row's MSE-optimal clipping ratio (module docstring)."""
    from mbq.quant.awq import rtn_clipped  # noqa: PLC0415

    w = weight.detach().to(torch.float32)
    o = w.shape[0]
    best_err: torch.Tensor | None = None
    best_r = torch.ones(o, device=w.device)
    for r in clip_ratios(grid):
        ratio = torch.full((o,), r, device=w.device)
        d = (w - dequantize(rtn_clipped(w, bits, group_size, symmetric, ratio)).to(w.device)).to(torch.float64)
        err = (d * d).sum(dim=1)
        if best_err is None:
            best_err = err
            continue
        better = err < best_err
        best_err = torch.where(better, err, best_err)
        best_r = torch.where(better, ratio, best_r)
    return rtn_clipped(w, bits, group_size, symmetric, best_r)


class OMSE:
    """MSE-optimal clipping of weights (per row) and of activations (per layer, calibrated)."""

    name = "omse"
    defaults: dict[str, Any] = {"group_size": None, "symmetric": True, "grid": DEFAULT_GRID}

    def canonical_options(self, options: Mapping[str, Any]) -> dict[str, Any]:
        unknown = sorted(set(options) - set(self.defaults))
        if unknown:
            raise ConfigError(f"unknown option(s) {', '.join(unknown)} for method 'omse'; valid: {', '.join(self.defaults)}")
        out = {**self.defaults, **dict(options)}
        gs = out["group_size"]
        if gs is not None and (isinstance(gs, bool) or not isinstance(gs, int) or gs not in GROUP_SIZES):
            raise ConfigError(f"group_size {gs!r} is not valid; valid: {', '.join(map(str, GROUP_SIZES))} or none")
        if not isinstance(out["symmetric"], bool):
            raise ConfigError(f"symmetric must be true or false, not {out['symmetric']!r}")
        g = out["grid"]
        if isinstance(g, bool) or not isinstance(g, int) or not 1 <= g <= 200:
            raise ConfigError(f"omse: grid must be an integer in 1..200, not {g!r}")
        return out

    def quantize(self, weight: torch.Tensor, bits: int, options: Mapping[str, Any], *, calib: Any = None) -> QuantizedWeight:
        if bits not in INT_BITS:
            raise ConfigError(f"omse cannot quantize to {bits} bits; valid: {', '.join(map(str, INT_BITS))}")
        o = self.canonical_options(options)
        return omse_quantize(weight, bits, group_size=o["group_size"], symmetric=o["symmetric"], grid=o["grid"])
