"""Which kernel path a model's forward takes on this machine, in words (stored with every run).

Examples: "fp32 eager; Linear+GELU fused (oneDNN)", "fp32 predictor compiled (inductor-freezing)",
"w8a8: int8 products by torch._int_mm", "w8a8: int8 products as exact float32 products
(torch._int_mm refused by its probe: crashed)". The words are built from the model itself
(its layer types, its dtype, whether its predictor is compiled) and from the probes' verdicts, so
they say what ran, not what was asked for.
"""

from __future__ import annotations

import torch
from torch import nn


def kernel_path(model: nn.Module) -> str:
    """The kernel path of `model`'s rollouts here (see the module docstring)."""
    from mbq.model.fused import FUSED_LINEAR_GELU
    from mbq.quant.w8a8 import W8A8Linear, uses_int_mm

    try:
        p = next(model.parameters())
        dtype, device = p.dtype, p.device.type
    except StopIteration:
        dtype, device = torch.float32, "cpu"
    base = {torch.float32: "fp32", torch.float16: "fp16", torch.bfloat16: "bf16"}.get(dtype, str(dtype))
    from mbq.kernels.compiled import compiled_status

    pred = getattr(model, "predictor", None)
    compiled = compiled_status(pred) if isinstance(pred, nn.Module) else None
    parts = [f"{base} predictor {compiled}" if compiled else f"{base} eager"]
    int8 = [m for m in model.modules() if isinstance(m, W8A8Linear)]
    plain_mlp = any(type(m) is nn.Linear for m in model.modules())
    if (device == "cpu" and dtype == torch.float32 and FUSED_LINEAR_GELU and plain_mlp and not int8
            and (not compiled or "failed" in compiled)):
        parts.append("Linear+GELU fused (oneDNN)")
    if int8:
        if device != "cpu":
            parts.append(f"w8a8: {len(int8)} int8 layers (torch._int_mm where CUDA allows)")
        else:
            from mbq.kernels.probe import PROBE_M, probe

            shapes = sorted({(m.in_features, m.out_features) for m in int8})
            if all(uses_int_mm(k, n) for k, n in shapes):
                parts.append(f"w8a8: {len(int8)} int8 layers, products by torch._int_mm")
            else:
                v = probe("int_mm", [(PROBE_M, k, n) for k, n in shapes], warn=False)
                why = "missing in this torch" if v.status == "ok" else f"refused by its probe: {v.status}"
                parts.append(f"w8a8: {len(int8)} int8 layers, products as exact float32 products (torch._int_mm {why})")
    from mbq.quant.activations import ActQuantLinear

    fq = [m for m in model.modules() if isinstance(m, ActQuantLinear)]
    if fq:
        widths = sorted({m.act_bits for m in fq})
        parts.append(f"{len(fq)} Linear inputs fake-quantized at {'/'.join(map(str, widths))} bits (float products)")
    return "; ".join(parts)
