"""Fake-quantized activations: the inputs of a variant's Linear layers rounded to 4..16-bit integers.

A variant may give any quantizable Linear an activation width (`ResolvedVariant.act_bits`: layer ->
bits in 4..16; a layer it does not list takes its input in float). The input x of such a layer is
replaced by its symmetric fake quantization before the product, on every device:

    qmax = 2^(b-1) - 1,   a = max(amax * clip, 1e-8),   q = clamp(round(x * (qmax / a)), -qmax, qmax),
    x~ = q * (a / qmax)

(round half to even, as torch.round; the level -2^(b-1) is never used, as for weights), where amax is
- per token (`granularity = "token"`, the default): max |x| over each row (each token's features);
- per tensor (`granularity = "tensor"`): max |x| over one example's whole input, i.e. every token of
  one leading-index entry. It is one scale per example rather than per call, so that an episode's
  outcome never depends on which other candidates share its planner call;
- static (`mode = "static"`, per tensor only): one number per layer, the max |x| over the layer's
  inputs on the calibration data of the recipe (`calib_episodes`, `calib_seed`: mbq.quant.calib draws
  it from the model's own world), taken on the model with its weights already quantized and its
  activations in float. The recipe is part of the variant's identity, so the static scales are
  reproducible bit for bit from it (and are stored in the artifact's JSON, so loading never
  recalibrates).
`clip` is 1 except under the method `omse`, which chooses each layer's clipping ratio on the same
calibration data (mbq.quant.omse). An all-zero row or example gets a = 1e-8 and codes 0, so it stays 0.

Under autograd (the gradient planner) the rounding is straight-through: the gradient is that of the
unquantized input; the forward value is unchanged.

Nothing of this is stored as weights, so a variant's sizes do not change with its activation widths.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from mbq.errors import ConfigError

ACT_BITS: tuple[int, ...] = tuple(range(4, 17))
GRANULARITIES: tuple[str, ...] = ("token", "tensor")
MODES: tuple[str, ...] = ("dynamic", "static")
ACT_EPS = 1e-8
ACT_DEFAULTS: dict[str, Any] = {"granularity": "token", "mode": "dynamic", "calib_episodes": 8, "calib_seed": 0}
# methods whose activation side is calibrated (their per-layer clipping ratios come from the recipe)
ACT_CALIBRATED_METHODS: tuple[str, ...] = ("omse",)


def check_act_bits(bits: Any, where: str) -> int:
    """An activation width (integer 4..16); ConfigError naming the valid ones."""
    if isinstance(bits, bool) or not isinstance(bits, (int, float)) or (isinstance(bits, float) and bits != int(bits)):
        raise ConfigError(f"{where}: activation bits must be an integer in 4..16, got {bits!r}")
    b = int(bits)
    if b not in ACT_BITS:
        raise ConfigError(f"{where}: {b} activation bits is not supported; valid: 4..16")
    return b


def canonical_act_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """Validate activation options and fill in the defaults (granularity, mode, calibration recipe)."""
    from mbq.quant.calib import CalibRecipe  # noqa: PLC0415

    unknown = sorted(set(options) - set(ACT_DEFAULTS))
    if unknown:
        raise ConfigError(f"unknown activation option(s) {', '.join(unknown)}; valid: {', '.join(ACT_DEFAULTS)}")
    out = {**ACT_DEFAULTS, **dict(options)}
    if out["granularity"] not in GRANULARITIES:
        raise ConfigError(f"activation granularity {out['granularity']!r}; valid: {', '.join(GRANULARITIES)}")
    if out["mode"] not in MODES:
        raise ConfigError(f"activation mode {out['mode']!r}; valid: {', '.join(MODES)}")
    if out["mode"] == "static" and out["granularity"] != "tensor":
        raise ConfigError("static activation scales are per tensor (a token's scale is only known from the token "
                          "itself); use granularity = \"tensor\" with mode = \"static\"")
    CalibRecipe(out["calib_episodes"], out["calib_seed"])
    return out


def needs_calibration(method: str, act_options: Mapping[str, Any]) -> bool:
    """Whether the activation side of a variant draws calibration data (static scales or OMSE's clipping)."""
    return act_options.get("mode") == "static" or method in ACT_CALIBRATED_METHODS


def identity_act_options(method: str, act_options: Mapping[str, Any]) -> dict[str, Any]:
    """The activation options that make up a variant's identity: the recipe only where it is used."""
    out = dict(act_options)
    if not needs_calibration(method, act_options):
        out.pop("calib_episodes", None)
        out.pop("calib_seed", None)
    return out


def fake_quant(x: torch.Tensor, bits: int, granularity: str = "token", scale: float | None = None,
               clip: float = 1.0) -> torch.Tensor:
    """Symmetric fake quantization of activations x (..., K) at `bits` (module docstring).

    granularity 'token': one range per row (last dim); 'tensor': one per leading index (x[i]); a
    static `scale` (the calibrated max |x|) overrides both. Computed in float32, returned in x's dtype.
    """
    qmax = float(2 ** (bits - 1) - 1)
    xf = x.to(torch.float32)
    if scale is not None:
        a = torch.tensor(max(float(scale) * clip, ACT_EPS), dtype=torch.float32, device=x.device)
    elif granularity == "token" or xf.dim() < 2:
        a = xf.abs().amax(dim=-1, keepdim=True)
        if clip != 1.0:
            a = a * clip
        a = a.clamp_(min=ACT_EPS)
    else:
        a = xf.abs().reshape(xf.shape[0], -1).amax(dim=1).reshape((xf.shape[0],) + (1,) * (xf.dim() - 1))
        if clip != 1.0:
            a = a * clip
        a = a.clamp_(min=ACT_EPS)
    q = torch.round(xf * (qmax / a)).clamp_(-qmax, qmax)
    return (q * (a / qmax)).to(x.dtype)


class ActQuantLinear(nn.Linear):
    """An nn.Linear whose input is fake-quantized first (see the module docstring).

    Shares the weight and bias of the Linear it was made from (same state-dict keys, so artifacts and
    state dicts are unchanged). Being a subclass, it never takes the fused Linear + GELU call, whose
    input would not pass through here. forward(x): x (..., I) -> (..., O).
    """

    def __init__(self, linear: nn.Linear, bits: int, granularity: str, scale: float | None = None, clip: float = 1.0):
        super().__init__(linear.in_features, linear.out_features, bias=linear.bias is not None, device="meta")
        self.weight = linear.weight
        self.bias = linear.bias
        self.act_bits = int(bits)
        self.act_granularity = granularity
        self.act_scale = None if scale is None else float(scale)
        self.act_clip = float(clip)

    def quantize_input(self, x: torch.Tensor) -> torch.Tensor:
        xq = fake_quant(x, self.act_bits, self.act_granularity, self.act_scale, self.act_clip)
        if torch.is_grad_enabled() and x.requires_grad:
            return x + (xq - x).detach()  # straight through the rounding
        return xq

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(self.quantize_input(x), self.weight, self.bias)

    def extra_repr(self) -> str:
        how = f"static max|x|={self.act_scale:.6g}" if self.act_scale is not None else f"dynamic per {self.act_granularity}"
        clip = f", clip={self.act_clip:.3g}" if self.act_clip != 1.0 else ""
        return f"{super().extra_repr()}, act_bits={self.act_bits}, {how}{clip}"


# ------------------------------------------------------------------------------------------------
# calibration of the activation side


class _InputRange:
    """Running max |x| of one layer's inputs."""

    def __init__(self) -> None:
        self.amax = 0.0

    def add(self, x: torch.Tensor) -> None:
        self.amax = max(self.amax, float(x.detach().abs().amax().to("cpu")))


_CLIP_ROWS = 4096


class _ClipErrors:
    """Sum over a layer's inputs of ||x - fake_quant(x; clip r)||^2 for each clipping ratio r."""

    def __init__(self, ratios: tuple[float, ...], bits: int, granularity: str, scale: float | None) -> None:
        self.ratios, self.bits, self.granularity, self.scale = ratios, bits, granularity, scale
        self.err = [0.0] * len(ratios)

    def add(self, x: torch.Tensor) -> None:
        x = x.detach().to(device="cpu", dtype=torch.float32)
        # a fixed strided subset of a large call's rows (per token) or examples (per tensor): the
        # search sees every part of the call, at a bounded cost per ratio
        if self.granularity == "token" or self.scale is not None:
            x = x.reshape(-1, x.shape[-1])
        if x.shape[0] > _CLIP_ROWS:
            x = x[:: -(-x.shape[0] // _CLIP_ROWS)]
        for k, r in enumerate(self.ratios):
            d = (x - fake_quant(x, self.bits, self.granularity, self.scale, r)).to(torch.float64)
            self.err[k] += float((d * d).sum())

    def best(self) -> float:
        return self.ratios[min(range(len(self.ratios)), key=lambda k: (self.err[k], k))]


def _run_hooks(model: nn.Module, data: Any, collectors: Mapping[str, Any]) -> None:
    """One calibration forward of `model` (encode every frame, then roll out) feeding each named
    layer's inputs to its collector's `add`."""
    from mbq.quant.calib import encode_calib, rollout_calib  # noqa: PLC0415

    mods = dict(model.named_modules())
    hooks = [mods[n].register_forward_pre_hook(lambda m, inp, c=c: c.add(inp[0])) for n, c in collectors.items()]
    try:
        z = encode_calib(model, data)
        if any(n.startswith("predictor.") for n in collectors):
            rollout_calib(model, data, z)
    finally:
        for h in hooks:
            h.remove()


@torch.no_grad()
def calibrate_activations(model: nn.Module, resolved: Any) -> dict[str, dict[str, float | None]]:
    """Per activation-quantized layer: {"scale": static max |x| or None, "clip": ratio}.

    model: the variant's weight-quantized float model (activations not yet quantized). Draws the
    calibration data of the variant's activation recipe only when it needs it (static scales, OMSE's
    clipping); otherwise every layer is {"scale": None, "clip": 1.0} and nothing runs.
    """
    from mbq.quant.calib import CalibRecipe, collect  # noqa: PLC0415

    act = dict(resolved.act_options)
    layers = dict(resolved.act_bits)
    out: dict[str, dict[str, float | None]] = {n: {"scale": None, "clip": 1.0} for n in layers}
    if not layers or not needs_calibration(resolved.method, act):
        return out
    data = collect(model, CalibRecipe.from_options(act))
    if act["mode"] == "static":
        ranges = {n: _InputRange() for n in layers}
        _run_hooks(model, data, ranges)
        for n, r in ranges.items():
            out[n]["scale"] = r.amax
    if resolved.method in ACT_CALIBRATED_METHODS:
        from mbq.quant.omse import clip_ratios  # noqa: PLC0415

        ratios = clip_ratios(int(resolved.options["grid"]))
        errs = {n: _ClipErrors(ratios, b, act["granularity"], out[n]["scale"]) for n, b in layers.items()}
        _run_hooks(model, data, errs)
        for n, e in errs.items():
            out[n]["clip"] = e.best()
    return out


def wrap_activations(model: nn.Module, resolved: Any, params: Mapping[str, Mapping[str, Any]] | None = None) -> nn.Module:
    """Swap (in place) every layer of `resolved.act_bits` for an ActQuantLinear; returns the model.

    params: per layer {"scale", "clip"} from `calibrate_activations` (or an artifact's JSON); None means
    dynamic and unclipped everywhere, and is refused for a variant that needs calibration.
    """
    act = dict(resolved.act_options)
    if params is None:
        if resolved.act_bits and needs_calibration(resolved.method, act):
            raise ConfigError(f"variant {resolved.name!r} needs its calibrated activation ranges")
        params = {}
    for name, bits in resolved.act_bits.items():
        parent_name, _, leaf = name.rpartition(".")
        parent = model.get_submodule(parent_name) if parent_name else model
        lin = getattr(parent, leaf)
        if isinstance(lin, ActQuantLinear):
            continue
        if not isinstance(lin, nn.Linear):
            raise ConfigError(f"activation quantization: {name} is not a Linear layer")
        p = params.get(name, {})
        scale = p.get("scale")
        setattr(parent, leaf, ActQuantLinear(lin, bits, act["granularity"], None if scale is None else float(scale),
                                             float(p.get("clip", 1.0))))
    return model


__all__ = [
    "ACT_BITS",
    "ActQuantLinear",
    "calibrate_activations",
    "canonical_act_options",
    "check_act_bits",
    "fake_quant",
    "wrap_activations",
]
