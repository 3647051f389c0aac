"""AWQ (Lin et al. 2023, "AWQ: Activation-aware Weight Quantization for LLM Compression and
Acceleration"), written from the paper; registered as the method `awq`.

Per layer, from its calibration inputs x (`calib.LayerStats`: H = sum x x^T, mean |x| per feature):
1. Scale search (only for a layer fed straight by a LayerNorm, see `foldable_norm`): for alpha on
   the grid 0, 1/grid, ..., 1, s = mean|x|^alpha (normalised by sqrt(max s * min s), clamped >= 1e-4),
   quantize W diag(s) with RTN and keep the alpha whose dequantized Q(W diag(s)) diag(s)^-1 gives the
   smallest output error on the calibration data, tr(D H D^T). alpha = 0 is s = 1, i.e. RTN, so the
   search is never worse than RTN on its calibration data.
   Storage: the chosen s is folded into the LayerNorm before the layer (its weight and bias divided
   by s; exact in real arithmetic, as the paper folds it into the previous operator), so the stored
   layer is plain RTN-form codes and scales of W diag(s): same packing, same size under the paper's
   convention (the LayerNorm's float32 parameters were counted before and still are). A layer whose
   input is not a LayerNorm output (attention output projections, second MLP layers) has nowhere to
   fold s into without a new stored tensor, so it gets s = 1.
2. Clip search (the paper's weight clipping, for every layer): per output row, the clipping ratio r on
   the grid 1, 0.95, ..., 0.5 of its max |w| (or of [lo, hi]) that minimises that row's output error
   on the calibration data (rows are independent under tr(D H D^T)); with per-group scales one ratio
   per row applies to all its groups. r = 1 is RTN's scale, so clipping never increases the error.
The model-level driver (sequential over the layers, LayerNorm folding) is `mbq.quant.calibrated`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from mbq.errors import ConfigError
from mbq.quant.calib import LayerStats
from mbq.quant.methods import QuantizedWeight, SCALE_EPS, _grouped, dequantize, qmax_of

CLIP_RATIOS: tuple[float, ...] = tuple(1.0 - 0.05 * k for k in range(11))  # 1.0 .. 0.5


@dataclass(frozen=True, eq=False)
class AWQResult:
    """qweight: codes of W diag(s); s: (I,) float32 input scales (ones when not searched); alpha: the
    chosen exponent (None when not searched); errors: output error per grid alpha."""

    qweight: QuantizedWeight
    s: torch.Tensor
    alpha: float | None
    errors: tuple[float, ...]


def rtn_clipped(w: torch.Tensor, bits: int, group_size: int | None, symmetric: bool,
                ratio: torch.Tensor | None = None) -> QuantizedWeight:
    """RTN of w (O, I) with each row's range shrunk by ratio (O,) (None: 1, exactly RTN)."""
    w = w.to(torch.float32)
    o, i = w.shape
    wg = _grouped(w, group_size)
    r = torch.ones(o, device=w.device) if ratio is None else ratio.to(torch.float32)
    r = r[:, None]
    if symmetric:
        qmax = qmax_of(bits)
        scale = torch.clamp(wg.abs().amax(dim=-1) * r, min=SCALE_EPS) / qmax
        q = torch.clamp(torch.round(wg / scale.unsqueeze(-1)), -qmax, qmax)
        codes, zeros = (q + qmax).to(torch.uint8), None
    else:
        levels = 2**bits - 1
        lo = torch.clamp(wg.amin(dim=-1), max=0.0) * r
        hi = torch.clamp(wg.amax(dim=-1), min=0.0) * r
        scale = torch.clamp(hi - lo, min=SCALE_EPS) / levels
        zero = torch.clamp(torch.round(-lo / scale), 0, levels)
        q = torch.clamp(torch.round(wg / scale.unsqueeze(-1)) + zero.unsqueeze(-1), 0, levels)
        codes, zeros = q.to(torch.uint8), zero.to(torch.uint8)
    codes = codes.reshape(o, -1)[:, :i].contiguous()
    return QuantizedWeight(codes=codes, scales=scale.contiguous(), zeros=zeros, bits=bits, group_size=group_size)


def _row_errors(d: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    d = d.to(torch.float64)
    return ((d @ H) * d).sum(dim=1)


def clip_search(w: torch.Tensor, H: torch.Tensor, bits: int, group_size: int | None, symmetric: bool) -> QuantizedWeight:
    """Per-row clipping ratio from CLIP_RATIOS minimising the row's output error tr(d H d^T)."""
    best_err = None
    best_r = torch.ones(w.shape[0], device=w.device)
    for r in CLIP_RATIOS:
        ratio = torch.full((w.shape[0],), r, device=w.device)
        err = _row_errors(w - dequantize(rtn_clipped(w, bits, group_size, symmetric, ratio)), H)
        if best_err is None:
            best_err = err
            continue
        better = err < best_err
        best_err = torch.where(better, err, best_err)
        best_r = torch.where(better, ratio, best_r)
    return rtn_clipped(w, bits, group_size, symmetric, best_r)


def awq_quantize(weight: torch.Tensor, stats: LayerStats, bits: int, *, group_size: int | None = None,
                 symmetric: bool = True, grid: int = 20, search_scale: bool = True, clip: bool = True) -> AWQResult:
    """AWQ of one weight (O, I) from its input statistics; see the module docstring."""
    w = weight.detach().to(device=stats.H.device, dtype=torch.float32)  # with its statistics, on the CPU
    i = w.shape[1]
    if stats.H.shape != (i, i):
        raise ConfigError(f"awq: calibration statistics are {tuple(stats.H.shape)}, weight has {i} inputs")
    x_mean = stats.abs_mean.to(torch.float32)
    best: tuple[float, float, torch.Tensor] | None = None
    errors: list[float] = []
    if search_scale:
        for k in range(grid + 1):
            alpha = k / grid
            s = scales_for(x_mean, alpha)
            wd = dequantize(rtn_clipped(w * s, bits, group_size, symmetric)) / s
            e = stats.output_sq_error(w, wd)
            errors.append(e)
            if best is None or e < best[0]:
                best = (e, alpha, s)
    s = best[2] if best is not None else torch.ones(i, device=w.device)
    alpha = best[1] if best is not None else None
    ws = w * s
    if clip:
        # the scaled layer sees inputs x / s: H' = diag(1/s) H diag(1/s)
        inv = (1.0 / s).to(torch.float64)
        qw = clip_search(ws, stats.H * inv[:, None] * inv[None, :], bits, group_size, symmetric)
    else:
        qw = rtn_clipped(ws, bits, group_size, symmetric)
    return AWQResult(qweight=qw, s=s, alpha=alpha, errors=tuple(errors))


def scales_for(x_mean: torch.Tensor, alpha: float) -> torch.Tensor:
    """AWQ's s = mean|x|^alpha, normalised by sqrt(max * min), clamped >= 1e-4 (float32, (I,))."""
    s = torch.clamp(x_mean.to(torch.float32), min=1e-4).pow(alpha)
    s = s / torch.sqrt(s.max() * s.min())
    return torch.clamp(s, min=1e-4)


class AWQ:
    """Activation-aware scaling (folded into the preceding LayerNorm) plus clip search."""

    name = "awq"
    calibrated = True
    defaults: dict[str, Any] = {"group_size": None, "symmetric": True, "grid": 20, "clip": True,
                                "calib_episodes": 8, "calib_seed": 0}

    def canonical_options(self, options: Mapping[str, Any]) -> dict[str, Any]:
        from mbq.quant.calibrated import check_common  # noqa: PLC0415

        out = check_common(self.name, self.defaults, options)
        g = out["grid"]
        if isinstance(g, bool) or not isinstance(g, int) or not 1 <= g <= 100:
            raise ConfigError(f"awq: grid must be an integer in 1..100, not {g!r}")
        if not isinstance(out["clip"], bool):
            raise ConfigError(f"awq: clip must be true or false, not {out['clip']!r}")
        return out

    def quantize(self, weight: torch.Tensor, bits: int, options: Mapping[str, Any], *, calib: Any = None) -> QuantizedWeight:
        """One layer without a LayerNorm to fold into (clip search only); calib: its LayerStats."""
        if not isinstance(calib, LayerStats):
            raise ConfigError("awq needs the layer's calibration statistics (quantize a whole model instead)")
        o = self.canonical_options(options)
        return awq_quantize(weight, calib, bits, group_size=o["group_size"], symmetric=o["symmetric"],
                            grid=o["grid"], search_scale=False, clip=o["clip"]).qweight

    def quantize_model(self, model: Any, resolved: Any) -> Any:
        from mbq.quant.calibrated import quantize_sequential  # noqa: PLC0415

        return quantize_sequential(model, resolved, self)
