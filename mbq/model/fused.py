"""Linear + exact GELU as one oneDNN call on the CPU (inference only).

Why: in the planner's rollouts the predictor's MLP is a (tokens x 68) @ (68 x 272) product followed by
an exact GELU over its (tokens x 272) output. Run as two calls, the GELU is a separate pass over that
output: 9 % of a rollout's CPU time in a profile of one 2048-token block, against 52 % for all the
Linear layers together. oneDNN, which torch's CPU build ships, can apply the GELU as a post-op of the
product (`torch.ops.mkldnn._linear_pointwise`, a private op of torch's CPU build), while the output
is still in cache; the rollouts ran about 6 % faster (README, measured figures).

The fused call is used only where it computes the same function: CPU, float32, no autograd, a plain
nn.Linear, an nn.GELU with approximate='none'. Everything else (training, GPUs, other dtypes, the
int8 layers of w8a8, a tanh GELU) runs the two modules as before. For the default model's widths the
fused result is bit-identical to the unfused one (tests/test_fused.py); for other widths oneDNN may
sum the products in another order, so results can differ in the last bits, as two BLAS libraries
would. Its rows never depend on how many rows share a call (from two rows up; the planner's calls
have hundreds), which the planner's batch-invariance relies on.

`FUSED_LINEAR_GELU` says whether the op exists and works here; it is probed once at import.
`flop_formulas()` teaches torch's FlopCounterMode the fused op's FLOPs (it knows only aten's).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _probe() -> bool:
    op = getattr(getattr(torch.ops, "mkldnn", None), "_linear_pointwise", None)
    if op is None or not torch.backends.mkldnn.is_available():
        return False
    try:
        g = torch.Generator().manual_seed(0)
        x = torch.randn((8, 16), generator=g, device="cpu")
        w = torch.randn((24, 16), generator=g, device="cpu")
        b = torch.randn(24, generator=g, device="cpu")
        with torch.no_grad():
            got = op(x, w, b, "gelu", [], "none")
            want = F.gelu(F.linear(x, w, b))
        return bool(got.shape == want.shape and torch.allclose(got, want, rtol=1e-5, atol=1e-5))
    except (RuntimeError, NotImplementedError, TypeError):
        return False


FUSED_LINEAR_GELU: bool = _probe()


def can_fuse(x: torch.Tensor, linear: nn.Module, act: nn.Module) -> bool:
    """Whether `act(linear(x))` may run as one fused oneDNN call (see the module docstring)."""
    return (
        FUSED_LINEAR_GELU
        and not torch.compiler.is_compiling()  # Inductor fuses (and freezes) the pair itself
        and not torch.is_grad_enabled()
        and type(linear) is nn.Linear
        and type(act) is nn.GELU
        and act.approximate == "none"
        and x.device.type == "cpu"
        and x.dtype == torch.float32
        and linear.weight.dtype == torch.float32
        and x.shape[-1] == linear.in_features
    )


def linear_act(x: torch.Tensor, linear: nn.Module, act: nn.Module) -> torch.Tensor:
    """act(linear(x)), fused into one oneDNN call where `can_fuse` allows; x: (..., in_features)."""
    if not can_fuse(x, linear, act):
        return act(linear(x))
    flat = x.reshape(-1, x.shape[-1])
    out = torch.ops.mkldnn._linear_pointwise(flat, linear.weight, linear.bias, "gelu", [], "none")
    return out.reshape(*x.shape[:-1], out.shape[-1])


def flop_formulas() -> dict:
    """FlopCounterMode(custom_mapping=...) entries for the fused op: 2 M K N, like aten's linear."""
    if not FUSED_LINEAR_GELU:
        return {}

    def linear_pointwise(x_shape, w_shape, *args, out_shape=None, **kwargs) -> int:
        m = 1
        for d in x_shape[:-1]:
            m *= d
        return 2 * m * x_shape[-1] * w_shape[0]

    return {torch.ops.mkldnn._linear_pointwise: linear_pointwise}  # keyed by the overload packet
