"""OmniQuant's learnable weight clipping (Shao et al. 2024, "OmniQuant: Omnidirectionally Calibrated
Quantization for Large Language Models"), written from the paper; registered as the method `omniquant`
(name suffix `_omni`).

Per layer, a clipping ratio per output row, r = sigmoid(theta) in (0, 1), shrinks the row's
quantization range (max |w| when symmetric, [lo, hi] when asymmetric, exactly as the clip ratio of
`awq.rtn_clipped`), and theta is trained by gradient descent (Adam, `steps` steps at learning rate
`lr`, the rounding passed straight through) on the layer's output error over the calibration data,
    L(theta) = tr((W - Q_r(W)) H (W - Q_r(W))^T) / n,    H = sum x x^T over the layer's n inputs,
so it needs no stored activations. theta starts at 4 (r = 0.982), as in the paper. The layers are
quantized sequentially by `calibrated.quantize_sequential`, each on the inputs the already-quantized
layers before it give it (the paper trains block by block with the same ordering).

What is left out, and said here so it can be checked: the paper's learnable equivalent transformation
(LET, per-channel scales and shifts between layers) and its separate lower/upper ratios; mbq learns one
ratio per row for both ends, which keeps the stored form the RTN code form (mbq.quant.methods), so the
variant packs, loads and counts in size exactly like RTN. Training is deterministic (fixed start,
full-batch gradients from H), so the variant is reproducible from its recipe.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from mbq.errors import ConfigError
from mbq.quant.calib import LayerStats
from mbq.quant.methods import SCALE_EPS, QuantizedWeight, _grouped, qmax_of

THETA_INIT = 4.0


def _ste_round(t: torch.Tensor) -> torch.Tensor:
    return t + (torch.round(t) - t).detach()


def clipped_dequant(w: torch.Tensor, ratio: torch.Tensor, bits: int, group_size: int | None, symmetric: bool) -> torch.Tensor:
    """Q_r(w) (O, I), differentiable in ratio (O,) through straight-through rounding; the values are
    those of `dequantize(awq.rtn_clipped(w, bits, group_size, symmetric, ratio))`."""
    o, i = w.shape
    wg = _grouped(w, group_size)
    r = ratio[:, None]
    if symmetric:
        qmax = qmax_of(bits)
        scale = torch.clamp(wg.abs().amax(dim=-1) * r, min=SCALE_EPS) / qmax
        q = torch.clamp(_ste_round(wg / scale.unsqueeze(-1)), -qmax, qmax)
        out = q * scale.unsqueeze(-1)
    else:
        levels = 2**bits - 1
        lo = torch.clamp(wg.amin(dim=-1), max=0.0) * r
        hi = torch.clamp(wg.amax(dim=-1), min=0.0) * r
        scale = torch.clamp(hi - lo, min=SCALE_EPS) / levels
        zero = torch.clamp(_ste_round(-lo / scale), 0, levels)
        q = torch.clamp(_ste_round(wg / scale.unsqueeze(-1)) + zero.unsqueeze(-1), 0, levels)
        out = (q - zero.unsqueeze(-1)) * scale.unsqueeze(-1)
    return out.reshape(o, -1)[:, :i]


def lwc_loss(w: torch.Tensor, ratio: torch.Tensor, stats: LayerStats, bits: int, group_size: int | None,
             symmetric: bool) -> torch.Tensor:
    """The calibration loss L (module docstring) at the clipping ratios `ratio` (O,)."""
    d = (w - clipped_dequant(w, ratio, bits, group_size, symmetric)).to(torch.float64)
    return ((d @ stats.H) * d).sum() / max(stats.n, 1)


def lwc_train(weight: torch.Tensor, stats: LayerStats, bits: int, *, group_size: int | None = None,
              symmetric: bool = True, steps: int = 100, lr: float = 0.05) -> tuple[torch.Tensor, list[float]]:
    """(the learned ratios (O,), the loss before each step and after the last)."""
    w = weight.detach().to(device="cpu", dtype=torch.float32)
    theta = torch.full((w.shape[0],), THETA_INIT, dtype=torch.float32, device="cpu", requires_grad=True)
    opt = torch.optim.Adam([theta], lr=lr)
    losses: list[float] = []
    with torch.enable_grad():
        for _ in range(steps):
            opt.zero_grad()
            loss = lwc_loss(w, torch.sigmoid(theta), stats, bits, group_size, symmetric)
            losses.append(float(loss.detach()))
            loss.backward()
            opt.step()
    with torch.no_grad():
        ratio = torch.sigmoid(theta).detach()
        losses.append(float(lwc_loss(w, ratio, stats, bits, group_size, symmetric)))
    return ratio, losses


def lwc_quantize(weight: torch.Tensor, stats: LayerStats, bits: int, **kw: Any) -> QuantizedWeight:
    """The weight quantized at its learned clipping ratios (RTN code form)."""
    from mbq.quant.awq import rtn_clipped  # noqa: PLC0415

    ratio, _ = lwc_train(weight, stats, bits, **kw)
    return rtn_clipped(weight.detach().to(device="cpu", dtype=torch.float32), bits, kw.get("group_size"),
                       kw.get("symmetric", True), ratio)


class OmniQuant:
    """Learnable weight clipping trained on the calibration episodes (module docstring)."""

    name = "omniquant"
    calibrated = True
    defaults: dict[str, Any] = {"group_size": None, "symmetric": True, "steps": 100, "lr": 0.05,
                                "calib_episodes": 8, "calib_seed": 0}

    def canonical_options(self, options: Mapping[str, Any]) -> dict[str, Any]:
        from mbq.quant.calibrated import check_common  # noqa: PLC0415

        out = check_common(self.name, self.defaults, options)
        s = out["steps"]
        if isinstance(s, bool) or not isinstance(s, int) or not 1 <= s <= 5000:
            raise ConfigError(f"omniquant: steps must be an integer in 1..5000, not {s!r}")
        lr = out["lr"]
        if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not 0 < float(lr) <= 1:
            raise ConfigError(f"omniquant: lr must be a number in (0, 1], not {lr!r}")
        out["lr"] = float(lr)
        return out

    def quantize(self, weight: torch.Tensor, bits: int, options: Mapping[str, Any], *, calib: Any = None) -> QuantizedWeight:
        """One layer from its calibration statistics (calib: its LayerStats)."""
        if not isinstance(calib, LayerStats):
            raise ConfigError("omniquant needs the layer's calibration statistics (quantize a whole model instead)")
        o = self.canonical_options(options)
        return lwc_quantize(weight, calib, bits, group_size=o["group_size"], symmetric=o["symmetric"],
                            steps=o["steps"], lr=o["lr"])

    def quantize_model(self, model: Any, resolved: Any) -> Any:
        from mbq.quant.calibrated import quantize_sequential  # noqa: PLC0415

        return quantize_sequential(model, resolved, self)
