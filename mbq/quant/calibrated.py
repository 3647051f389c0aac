"""The model-level driver of the calibrated methods (GPTQ, AWQ, OmniQuant's LWC): sequential, layer by layer.

`quantize_sequential(model, resolved, method)` draws the calibration data of the variant's recipe
(`calib_episodes`, `calib_seed`; see mbq.quant.calib), then works on a copy of the model, in module
order: every integer-width layer of the encoder first, its statistics taken on `encode` of the
calibration frames by the copy whose earlier layers are already quantized; then every layer of the
predictor, on the rollouts from the starts encoded by the already-quantized encoder under the
planner's action samples. So each layer sees the inputs it will see in the quantized model (the
paper's sequential GPTQ). A quantized layer's dequantized weight (and, for AWQ, its folded
LayerNorm) is written into the copy before the next layer's statistics are taken.

It returns a `ModelQuant`: the QuantizedWeight of every integer-width layer and the float tensors
the method changed outside the quantized weights (AWQ's LayerNorm weights and biases, by
state-dict key), which `apply_variant` and the artifact writer store in place of the model's.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from mbq.errors import ConfigError
from mbq.quant.calib import CalibRecipe, block_input, block_stats, capture_stats, collect, encode_calib
from mbq.quant.groups import encoder_block_of, group_of
from mbq.quant.methods import GROUP_SIZES, INT_BITS, QuantizedWeight, dequantize


@dataclass(frozen=True, eq=False)
class ModelQuant:
    """qweights: layer name -> QuantizedWeight; overrides: state-dict key -> float tensor."""

    qweights: dict[str, QuantizedWeight]
    overrides: dict[str, torch.Tensor] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)


def check_common(name: str, defaults: Mapping[str, Any], options: Mapping[str, Any]) -> dict[str, Any]:
    """Validate the options every calibrated method shares (group_size, symmetric, the recipe)."""
    unknown = sorted(set(options) - set(defaults))
    if unknown:
        raise ConfigError(f"unknown option(s) {', '.join(unknown)} for method {name!r}; valid: {', '.join(defaults)}")
    out = {**defaults, **dict(options)}
    gs = out["group_size"]
    if gs is not None and (isinstance(gs, bool) or not isinstance(gs, int) or gs not in GROUP_SIZES):
        raise ConfigError(f"group_size {gs!r} is not valid; valid: {', '.join(map(str, GROUP_SIZES))} or none")
    if not isinstance(out["symmetric"], bool):
        raise ConfigError(f"symmetric must be true or false, not {out['symmetric']!r}")
    CalibRecipe(out["calib_episodes"], out["calib_seed"])  # raises ConfigError on a bad recipe
    return out


# A Linear fed straight by a LayerNorm (the only place an AWQ input scale can be folded into without a
# new stored tensor): suffix of the Linear's name -> suffix of the LayerNorm's, same parent.
_FOLD_RULES: tuple[tuple[str, str], ...] = (
    ("attn.qkv", "norm1"),      # mbq.model.vit.Block
    ("mlp.fc1", "norm2"),
    ("to_qkv", "norm"),         # mbq.model.predictor.Attention
    ("net.1", "net.0"),         # mbq.model.predictor.FeedForward
)


def foldable_norm(name: str, modules: Mapping[str, nn.Module]) -> str | None:
    """The LayerNorm (module name) whose output is exactly the input of Linear `name`, or None."""
    for lin, norm in _FOLD_RULES:
        if name == lin or name.endswith("." + lin):
            parent = name[: -len(lin)]
            cand = parent + norm
            m = modules.get(cand)
            if isinstance(m, nn.LayerNorm) and m.elementwise_affine and m.bias is not None:
                return cand
    return None


@torch.no_grad()
def quantize_sequential(model: nn.Module, resolved: Any, method: Any) -> ModelQuant:
    """Quantize every integer-width layer of `resolved` with the calibrated `method` (GPTQ or AWQ),
    sequentially; see the module docstring. model: a WorldModelNet on a real device (unchanged)."""
    from mbq.quant.awq import awq_quantize  # noqa: PLC0415
    from mbq.quant.gptq import gptq_quantize  # noqa: PLC0415

    opts = dict(resolved.options)
    recipe = CalibRecipe.from_options(opts)
    work = copy.deepcopy(model).eval()
    data = collect(work, recipe)
    modules = dict(work.named_modules())
    todo = [(n, b) for n, b in resolved.bitmap.items() if b in INT_BITS]
    order = {n: i for i, n in enumerate(modules)}
    todo.sort(key=lambda nb: (group_of(nb[0]) != "encoder", order[nb[0]]))
    qweights: dict[str, QuantizedWeight] = {}
    overrides: dict[str, torch.Tensor] = {}
    alphas: dict[str, float] = {}
    z_all = None
    enc_blocks = getattr(getattr(work, "encoder", None), "blocks", None)
    cached: dict[int, torch.Tensor] = {}  # encoder block index -> its input, earlier layers quantized
    for name, bits in todo:
        stage = group_of(name)
        k = encoder_block_of(name)
        if stage == "predictor" and z_all is None:
            z_all = encode_calib(work, data)
        if k is not None and isinstance(enc_blocks, nn.ModuleList):
            # an encoder block's layers only depend on its input: run the block alone from its cached
            # input (taken once, when the block's first layer is reached) instead of the whole encoder
            blk = enc_blocks[k]
            if k not in cached:
                cached = {k: block_input(work, data, blk)}
            rel = name[len(f"encoder.blocks.{k}."):]
            stats = block_stats(blk, cached[k], [rel])[0][rel]
        else:
            stats = capture_stats(work, data, [name], stage, z_all)[name]
        lin = modules[name]
        if method.name == "gptq":
            qw = gptq_quantize(lin.weight, stats, bits, group_size=opts["group_size"], symmetric=opts["symmetric"],
                               damp=opts["damp"], act_order=opts["act_order"])
        elif method.name == "omniquant":
            from mbq.quant.omniquant import lwc_quantize  # noqa: PLC0415

            qw = lwc_quantize(lin.weight, stats, bits, group_size=opts["group_size"], symmetric=opts["symmetric"],
                              steps=opts["steps"], lr=opts["lr"])
        else:
            norm = foldable_norm(name, modules)
            res = awq_quantize(lin.weight, stats, bits, group_size=opts["group_size"], symmetric=opts["symmetric"],
                               grid=opts["grid"], search_scale=norm is not None, clip=opts["clip"])
            qw = res.qweight
            if norm is not None:
                ln = modules[norm]
                ln.weight.div_(res.s.to(ln.weight.dtype))
                ln.bias.div_(res.s.to(ln.bias.dtype))
                overrides[f"{norm}.weight"] = ln.weight.detach().clone()
                overrides[f"{norm}.bias"] = ln.bias.detach().clone()
                alphas[name] = float(res.alpha)
        lin.weight.copy_(dequantize(qw).to(lin.weight.dtype))
        qweights[name] = qw
    return ModelQuant(qweights=qweights, overrides=overrides,
                      info={"calib_frames": int(data.images.shape[0]), "calib_rollouts": int(data.actions.shape[0]),
                            "alphas": alphas})
