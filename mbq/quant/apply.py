"""Apply a resolved variant to a model: a quantized copy with the same interface.

Weights are quantized and dequantized in place in a deep copy (fake quantization), so the copy plugs
into the planner unchanged. Width 16 rounds a tensor through half precision; `rest_bits = 16` (the
`fp16` variant) does so for every float parameter and persistent buffer. The artifact loader
(`artifact.py`) produces bit-identical weights through the same `dequantize`.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from mbq.errors import ConfigError
from mbq.model.rowblocks import single_threaded
from mbq.quant.groups import all_linears, quantizable_linears
from mbq.quant.methods import INT_BITS, QuantizedWeight, dequantize, get_method
from mbq.quant.variants import ResolvedVariant


def _check_layers(model: nn.Module, resolved: ResolvedVariant) -> dict[str, nn.Linear]:
    """The model's Linear layers, after checking the bit map covers exactly its quantizable ones."""
    linears = all_linears(model)
    quant = set(quantizable_linears(model))
    missing = [n for n in resolved.bitmap if n not in quant]
    extra = sorted(quant - set(resolved.bitmap))
    if missing or extra:
        what = f"{missing[0]!r} is not a quantizable Linear of this model" if missing else f"{extra[0]!r} is not in its bit map"
        raise ConfigError(
            f"variant {resolved.name!r} was resolved for another model ({what}); resolve it against this model"
        )
    return linears


def quantize_layers(
    model: nn.Module, resolved: ResolvedVariant, calib: Mapping[str, Any] | None = None
) -> dict[str, QuantizedWeight]:
    """QuantizedWeight of every integer-width layer of the variant, by module name.

    calib: optional per-layer calibration data by module name (e.g. input statistics), handed to the
    method as `calib=`; RTN ignores it, calibrated methods (GPTQ, AWQ) need it.
    """
    linears = _check_layers(model, resolved)
    method = get_method(resolved.method)
    if (getattr(method, "quantize_model", None) is not None and calib is None
            and any(b in INT_BITS for b in resolved.bitmap.values())):
        return dict(quantize_with_overrides(model, resolved)[0])
    out = {}
    for name, bits in resolved.bitmap.items():
        if bits in INT_BITS:
            w = linears[name].weight
            if w.is_meta:
                raise ConfigError("cannot quantize the weights of a meta-device model; load real weights first")
            extra = None if calib is None else calib.get(name)
            if resolved.method == "hqq":  # many small element-wise passes: one thread (OpenMP barriers)
                with single_threaded():
                    out[name] = method.quantize(w.detach(), bits, resolved.options, calib=extra)
            else:
                out[name] = method.quantize(w.detach(), bits, resolved.options, calib=extra)
    return out


def quantize_with_overrides(
    model: nn.Module, resolved: ResolvedVariant, calib: Mapping[str, Any] | None = None
) -> tuple[dict[str, QuantizedWeight], dict[str, torch.Tensor]]:
    """(QuantizedWeight by layer name, float tensors the method changed by state-dict key).

    A calibrated method (GPTQ, AWQ) quantizes the whole model at once through its `quantize_model`
    hook (mbq.quant.calibrated: sequential, from its recorded calibration recipe); AWQ also returns
    the LayerNorm parameters it folded its input scales into. Other methods go layer by layer.
    """
    hook = getattr(get_method(resolved.method), "quantize_model", None)
    if hook is None or not (any(b in INT_BITS for b in resolved.bitmap.values()) or resolved.act_bits):
        return quantize_layers(model, resolved, calib), {}
    _check_layers(model, resolved)
    if any(p.is_meta for p in model.parameters()):
        raise ConfigError("cannot quantize the weights of a meta-device model; load real weights first")
    with single_threaded():
        mq = hook(model, resolved)
    return mq.qweights, mq.overrides


def _through_half(t: torch.Tensor) -> torch.Tensor:
    return t.to(torch.float16).to(t.dtype)


def float_width(name: str, resolved: ResolvedVariant) -> int:
    """Storage width (16/32) of a non-quantized-weight tensor `name` (a state-dict key) under the variant.

    Biases of Linear layers at 16 or 32 follow their layer; everything else follows rest_bits.
    """
    mod, _, leaf = name.rpartition(".")
    b = resolved.bitmap.get(mod)
    if b is not None and b in (16, 32) and leaf in ("weight", "bias"):
        return b
    return resolved.rest_bits


@torch.no_grad()
def apply_variant(
    model: nn.Module, resolved: ResolvedVariant, *, calib: Mapping[str, Any] | None = None
) -> nn.Module:
    """A quantized deep copy of `model` under `resolved` (the original is untouched).

    model: a real-device nn.Module with the names the variant was resolved against.
    calib: per-layer calibration data for calibrated methods (see `quantize_layers`).
    Returns the copy in eval mode; its forward is the original's.
    """
    qweights, overrides = quantize_with_overrides(model, resolved, calib)
    out = fake_quant_copy(model, resolved, qweights, overrides)
    return finalize(out, resolved, qweights, act_params_of(out, resolved))


def act_params_of(model: nn.Module, resolved: ResolvedVariant) -> dict[str, dict[str, Any]] | None:
    """The calibrated activation ranges of `resolved` on its weight-quantized `model`
    (mbq.quant.activations.calibrate_activations), or None for a variant without activation widths."""
    if not resolved.act_bits:
        return None
    from mbq.quant.activations import calibrate_activations  # noqa: PLC0415

    return calibrate_activations(model, resolved)


@torch.no_grad()
def fake_quant_copy(model: nn.Module, resolved: ResolvedVariant, qweights: Mapping[str, QuantizedWeight],
                    overrides: Mapping[str, torch.Tensor]) -> nn.Module:
    """A deep copy of `model` with the dequantized weights, the method's overrides and the float
    widths of `resolved` written in (activations and run-time layers not yet applied)."""
    out = copy.deepcopy(model)
    linears = dict(out.named_modules())
    for name, qw in qweights.items():
        w = linears[name].weight
        w.copy_(dequantize(qw).to(w.dtype))
    quantized = {f"{n}.weight" for n in qweights}
    seen: set[int] = set()
    for key, t in out.state_dict(keep_vars=True).items():
        if key in quantized or id(t) in seen or not t.is_floating_point():
            continue
        seen.add(id(t))
        if key in overrides:
            t.data.copy_(overrides[key].to(t.dtype))
        if float_width(key, resolved) == 16:
            t.data.copy_(_through_half(t.data))
    return out


def finalize(
    model: nn.Module, resolved: ResolvedVariant, qweights: Mapping[str, QuantizedWeight] | None = None,
    act_params: Mapping[str, Mapping[str, Any]] | None = None,
) -> nn.Module:
    """Hand a fake-quantized model to its method's `finalize` hook, if it has one (w8a8 swaps in
    int8 layers there, from `qweights` where given), then fake-quantize the inputs of the layers
    with activation widths (act_params: their calibrated ranges, see `act_params_of`); the model in
    eval mode."""
    hook = getattr(get_method(resolved.method), "finalize", None)
    out = (hook(model, resolved, qweights) if hook is not None else model).eval()
    if resolved.act_bits:
        from mbq.quant.activations import wrap_activations  # noqa: PLC0415

        out = wrap_activations(out, resolved, act_params).eval()
    if getattr(resolved, "compute", "fp32") != "fp32":
        out.compute_precision = resolved.compute  # WorldModelNet's encode and rollout under autocast
    return out
