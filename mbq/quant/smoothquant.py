"""SmoothQuant (Xiao et al. 2023, "SmoothQuant: Accurate and Efficient Post-Training Quantization for
Large Language Models"), written from the paper; registered as the method `smoothquant` (name suffix `_sq`).

Activation outliers sit in a few input channels; SmoothQuant migrates them into the weights with a
per-channel scale s (I,) that leaves the layer's function unchanged in exact arithmetic:
    y = x W^T = (x diag(1/s)) (W diag(s))^T,   s_j = max|x_j|^alpha / max|W[:, j]|^(1 - alpha)
(max |x_j| over the layer's calibration inputs, max |W[:, j]| over its output rows; alpha, the
migration strength, 0.5 by default as in the paper). A channel never active in the calibration data, or
whose weight column is zero, keeps s_j = 1. As in the paper, x diag(1/s) is folded into the operator
before the layer: only Linear layers fed straight by a LayerNorm (the attention's qkv and the MLP's first
layer, `calibrated.foldable_norm`) are smoothed, their LayerNorm's weight and bias divided by s; the
others keep s = 1. The smoothed weight W diag(s) is then quantized with RTN (per channel or per group,
symmetric or not), and the activations with the variant's activation widths (mbq.quant.activations),
whose ranges the migration has flattened.

The statistics come from the calibration recipe in the method's options (`calib_episodes`,
`calib_seed`; mbq.quant.calib draws the data from the model's own world), taken on the float model in
one pass: the transform leaves every layer's input unchanged, so the order does not matter.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from mbq.errors import ConfigError
from mbq.quant.methods import RTN, QuantizedWeight

SMOOTH_EPS = 1e-5


def smooth_scales(x_max: torch.Tensor, w: torch.Tensor, alpha: float) -> torch.Tensor:
    """s (I,) float32 from the per-channel max |x| (I,) and the weight (O, I); 1 where undefined."""
    xm = x_max.to(torch.float32)
    wm = w.detach().abs().amax(dim=0).to(xm.device, torch.float32)
    ok = (xm > 0) & (wm > 0)
    s = xm.clamp(min=SMOOTH_EPS).pow(alpha) / wm.clamp(min=SMOOTH_EPS).pow(1.0 - alpha)
    s = torch.where(ok, s.clamp(min=SMOOTH_EPS), torch.ones_like(s))
    return s


class _ChannelMax:
    def __init__(self, i: int) -> None:
        self.m = torch.zeros(i, dtype=torch.float32, device="cpu")

    def add(self, x: torch.Tensor) -> None:
        x = x.detach().reshape(-1, x.shape[-1]).abs().amax(dim=0).to(device="cpu", dtype=torch.float32)
        torch.maximum(self.m, x, out=self.m)


def channel_max(model: nn.Module, data: Any, names: Sequence[str]) -> dict[str, torch.Tensor]:
    """Per-input-channel max |x| (I,) of the named Linear layers on the calibration forward
    (encode every frame, roll out from the starts)."""
    from mbq.quant.activations import _run_hooks  # noqa: PLC0415

    mods = dict(model.named_modules())
    got = {n: _ChannelMax(mods[n].in_features) for n in names}
    _run_hooks(model, data, got)
    return {n: g.m for n, g in got.items()}


@torch.no_grad()
def smoothing(model: nn.Module, x_max: Mapping[str, torch.Tensor], alpha: float) -> dict[str, torch.Tensor]:
    """The smoothed float tensors by state-dict key: every named layer that has a foldable LayerNorm
    gets W diag(s) and its LayerNorm weight / s, bias / s. `model` is left unchanged."""
    from mbq.quant.calibrated import foldable_norm  # noqa: PLC0415

    mods = dict(model.named_modules())
    out: dict[str, torch.Tensor] = {}
    for name, xm in x_max.items():
        norm = foldable_norm(name, mods)
        if norm is None:
            continue
        lin, ln = mods[name], mods[norm]
        s = smooth_scales(xm, lin.weight, alpha).to(lin.weight.device)
        out[f"{name}.weight"] = (lin.weight.detach().to(torch.float32) * s).to(lin.weight.dtype)
        out[f"{norm}.weight"] = (ln.weight.detach().to(torch.float32) / s).to(ln.weight.dtype)
        out[f"{norm}.bias"] = (ln.bias.detach().to(torch.float32) / s).to(ln.bias.dtype)
    return out


def smoothed_copy(model: nn.Module, overrides: Mapping[str, torch.Tensor]) -> nn.Module:
    """A copy of `model` with the smoothed tensors written in (no quantization)."""
    out = copy.deepcopy(model)
    sd = out.state_dict(keep_vars=True)
    with torch.no_grad():
        for k, v in overrides.items():
            sd[k].data.copy_(v)
    return out


class SmoothQuant:
    """Per-channel migration of activation outliers into the weights, then RTN (module docstring)."""

    name = "smoothquant"
    calibrated = True
    defaults: dict[str, Any] = {"group_size": None, "symmetric": True, "alpha": 0.5, "calib_episodes": 8,
                                "calib_seed": 0}

    def canonical_options(self, options: Mapping[str, Any]) -> dict[str, Any]:
        from mbq.quant.calibrated import check_common  # noqa: PLC0415

        out = check_common(self.name, self.defaults, options)
        a = out["alpha"]
        if isinstance(a, bool) or not isinstance(a, (int, float)) or not 0.0 <= float(a) <= 1.0:
            raise ConfigError(f"smoothquant: alpha (migration strength) must be a number in 0..1, not {a!r}")
        out["alpha"] = float(a)
        return out

    def quantize(self, weight: torch.Tensor, bits: int, options: Mapping[str, Any], *, calib: Any = None) -> QuantizedWeight:
        """One layer on its own: nothing to migrate into, so RTN of the weight."""
        o = self.canonical_options(options)
        return RTN().quantize(weight, bits, {"group_size": o["group_size"], "symmetric": o["symmetric"]})

    @torch.no_grad()
    def quantize_model(self, model: nn.Module, resolved: Any) -> Any:
        from mbq.quant.calib import CalibRecipe, collect  # noqa: PLC0415
        from mbq.quant.calibrated import ModelQuant  # noqa: PLC0415
        from mbq.quant.methods import INT_BITS  # noqa: PLC0415

        opts = dict(resolved.options)
        work = copy.deepcopy(model).eval()
        names = [n for n, b in resolved.bitmap.items() if b in INT_BITS or n in resolved.act_bits]
        data = collect(work, CalibRecipe.from_options(opts))
        overrides = smoothing(work, channel_max(work, data, names), opts["alpha"])
        rtn_opts = {"group_size": opts["group_size"], "symmetric": opts["symmetric"]}
        qweights: dict[str, QuantizedWeight] = {}
        sd = work.state_dict()
        for n, b in resolved.bitmap.items():
            if b in INT_BITS:
                w = overrides.get(f"{n}.weight", sd[f"{n}.weight"])
                qweights[n] = RTN().quantize(w, b, rtn_opts)
        # a float-width layer that was smoothed keeps its smoothed float weight
        overrides = {k: v for k, v in overrides.items() if k.removesuffix(".weight") not in qweights}
        return ModelQuant(qweights=qweights, overrides=overrides,
                          info={"calib_frames": int(data.images.shape[0]), "smoothed": len(overrides)})
