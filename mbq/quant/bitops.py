"""BitOps: weight bits x activation bits x multiply-accumulates, summed over a variant's Linear layers.

The multiply-accumulates of each quantizable Linear are counted on the model itself, with forward
hooks (rows x in_features x out_features per call), for one planning unit of work: encoding one
frame and one predictor step of one candidate from a one-frame history (`rollout` of one action).
A layer's weight width is its bit-map width (32 or 16 for float layers); its activation width is the
variant's activation width for that layer, 8 for the 8-bit layers of the method w8a8, else the
width its input is computed in (32; 16 under `rest_bits` 16 or a `@bf16/@fp16` compute precision).
So fp32 counts 32 x 32 per MAC, uniform_int4 4 x 32 and w4a8 4 x 8. The attention products are not
Linear layers and are left out (they are the same for every variant).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from mbq.quant.groups import group_of, quantizable_linears


@torch.no_grad()
def linear_macs(model: nn.Module) -> dict[str, int]:
    """layer -> multiply-accumulates of one encoded frame plus one predictor step (module docstring).

    model: a WorldModelNet with real weights (calibration inputs are drawn from its own world)."""
    from mbq.quant.calib import CalibRecipe, collect, encode_calib, rollout_calib  # noqa: PLC0415

    lins = quantizable_linears(model)
    macs = {n: 0 for n in lins}

    def hook(name: str):
        def f(mod: nn.Module, inp: tuple) -> None:
            x = inp[0]
            macs[name] += int(x.numel() // x.shape[-1]) * mod.in_features * mod.out_features
        return f

    from mbq.quant.calib import CALIB_SAMPLES  # noqa: PLC0415

    data = collect(model, CalibRecipe(1, 0))
    one = type(data)(images=data.images[:1], proprio=data.proprio[:1],
                     start_index=torch.zeros(1, dtype=torch.long, device="cpu"),
                     actions=data.actions[:CALIB_SAMPLES, :1])
    hooks = [m.register_forward_pre_hook(hook(n)) for n, m in lins.items()]
    try:
        z = encode_calib(model, one)
        enc = {n: v for n, v in macs.items()}
        for n in macs:
            macs[n] = 0
        rollout_calib(model, one, z)  # CALIB_SAMPLES copies of the start: divide them out below
    finally:
        for h in hooks:
            h.remove()
    return {n: enc[n] if group_of(n) == "encoder" else macs[n] // CALIB_SAMPLES for n in lins}


def bitops(resolved: Any, macs: Mapping[str, int]) -> dict[str, int]:
    """Per group ('encoder', 'predictor', 'total'): sum of MACs x weight bits x activation bits."""
    inputs = resolved.input_bits()
    float_in = 16 if resolved.rest_bits == 16 or getattr(resolved, "compute", "fp32") != "fp32" else 32
    out = {"encoder": 0, "predictor": 0}
    for n, w in resolved.bitmap.items():
        a = inputs.get(n, float_in)
        out[group_of(n)] += int(macs.get(n, 0)) * int(w) * int(a)
    out["total"] = out["encoder"] + out["predictor"]
    return out
