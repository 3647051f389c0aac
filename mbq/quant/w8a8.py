"""`w8a8`: int8 weights, int8 activations, int8 matrix products.

A separately named method (not `rtn`), because it changes what the model computes at run time, not
only how its weights are stored:

- weights: symmetric round-to-nearest per output channel at 8 bits, exactly `rtn`'s codes
  (s_w[o] = max|W[o]| / 127, q_w = round(W / s_w)); stored, packed and sized like any 8-bit layer, so
  artifacts and the paper-size convention need nothing new. At run time each quantized Linear keeps
  only its int8 weight (no float copy).
- activations: quantized dynamically per token (per row of the flattened input), symmetric:
  s_x[m] = max|x[m]| / 127, q_x = round(x * (127 / max|x[m]|)) (ties to even); |q_x| <= 127 by
  construction, so no clamp is needed. An all-zero row gets s_x = 1e-8 / 127 and codes 0.
- product: acc = q_x @ q_w^T in exact int32 arithmetic, y = acc * s_x[m] * s_w[o] + bias.
- gradients (only where autograd records, e.g. the gradient planner mbq.plan.gd): straight through the
  activation rounding, i.e. the gradient of x @ (s_w * q_w)^T; the forward value is unchanged.

The int32 product runs through `torch._int_mm` (oneDNN / AMX / VNNI kernels on CPU) where it is
available and, on the CPU, where it passed its child-process probe at the layers' shapes on this
machine (mbq.kernels.probe: on an AVX2-only AMD EPYC it ran at 0.02x the exact float product's
speed, so there it is refused with one warning line). Where it is not (older torch, or a CUDA shape it refuses: K or N not a multiple of 8, or
M <= 16), the fallback computes the same exact integers through a float matmul: every product of two
int8 codes is at most 127^2 = 16129, so a K-term sum is exact in float32 while K * 16129 < 2^24
(K <= 1040) and in float64 beyond. The two backends therefore give bit-identical accumulators.

The method registers itself as `w8a8` and supplies `finalize(model, resolved)`, which swaps every
8-bit Linear of a fake-quantized model (from `apply_variant` or `load_artifact`, whose weights are
bit-identical) for a `W8A8Linear` holding the int8 codes of that weight. Layers a bit map keeps at
16/32 bits stay float Linear layers, so "w8a8 for the predictor only" is a bit map with
`[method] name = "w8a8"` and `"encoder.*" = 32`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from mbq.errors import ConfigError
from mbq.quant.methods import RTN, SCALE_EPS, QuantizedWeight, register_method

ACT_EPS = 1e-8
_EXACT_F32_K = 1040  # 1040 * 127^2 < 2^24: int8 dot products of this length are exact in float32


def _probe_int_mm() -> bool:
    """Whether torch._int_mm works on CPU here (and gives the exact integers)."""
    fn = getattr(torch, "_int_mm", None)
    if fn is None:
        return False
    try:
        a = torch.arange(-64, 64, dtype=torch.int8, device="cpu").reshape(32, 4)
        b = torch.arange(-16, 16, dtype=torch.int8, device="cpu").reshape(4, 8)
        return bool(torch.equal(fn(a, b), a.to(torch.int32) @ b.to(torch.int32)))
    except (RuntimeError, NotImplementedError):
        return False


INT_MM_CPU: bool = _probe_int_mm()
# (K, N) -> whether torch._int_mm passed its child-process probe at that shape on this machine
# (mbq.kernels.probe: a crash, a wrong result or a slowdown against the exact float product keeps
# that shape on the float product, whose integers are the same)
_INT_MM_SHAPES: dict[tuple[int, int], bool] = {}


def prepare_int_mm(shapes: "list[tuple[int, int]]") -> bool:
    """Probe torch._int_mm at the (K, N) shapes of a model's int8 layers (one child process for all,
    cached per machine); True when it will be used for them. Without the kernel, False at once."""
    if not INT_MM_CPU:
        return False
    todo = sorted({(int(k), int(n)) for k, n in shapes} - set(_INT_MM_SHAPES))
    if todo:
        from mbq.kernels.probe import PROBE_M, probe

        ok = probe("int_mm", [(PROBE_M, k, n) for k, n in todo]).ok
        _INT_MM_SHAPES.update({s: ok for s in todo})
    return all(_INT_MM_SHAPES[(int(k), int(n))] for k, n in shapes)


def uses_int_mm(k: int, n: int) -> bool:
    """Whether a CPU int8 product of inner width k and n columns runs through torch._int_mm here."""
    return INT_MM_CPU and prepare_int_mm([(k, n)])


def int8_matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Exact int32 product of int8 matrices: a (M, K) @ b (K, N) -> (M, N) int32.

    torch._int_mm where the device and shapes allow it, else the exact float fallback (module docstring).
    """
    m, k = a.shape
    n = b.shape[1]
    if a.device.type == "cpu" and uses_int_mm(k, n):
        return torch._int_mm(a, b)
    if a.device.type == "cuda" and m > 16 and k % 8 == 0 and n % 8 == 0:
        return torch._int_mm(a, b)
    dt = torch.float32 if k <= _EXACT_F32_K else torch.float64
    return (a.to(dt) @ b.to(dt)).round_().to(torch.int32)


def quantize_activations(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-token symmetric int8: x (M, K) float -> (codes (M, K) int8, scales (M, 1) float32)."""
    # abs().amax(): 15x faster on CPU than vector_norm(ord=inf) for these shapes
    amax = x.abs().amax(dim=1, keepdim=True).clamp_(min=ACT_EPS)
    t = x * (127.0 / amax)
    t.round_()
    return t.to(torch.int8), amax / 127.0


class W8A8Linear(nn.Module):
    """A Linear that runs in int8: weight codes (O, I) int8 + per-channel scales, dynamic int8 inputs.

    forward(x): x (..., I) float -> (..., O) float of x's dtype.
    Buffers: `weight_t` (I, O) int8 (the codes, transposed once for the product), `weight_scale` (O,)
    float32; `bias` (O,) float or None.
    """

    def __init__(self, codes: torch.Tensor, scales: torch.Tensor, bias: torch.Tensor | None):
        super().__init__()
        if codes.dtype != torch.int8 or codes.dim() != 2:
            raise ConfigError("W8A8Linear needs (O, I) int8 weight codes")
        self.out_features, self.in_features = codes.shape
        # (I, O) contiguous: the layout torch._int_mm's CPU kernels take fastest for these widths
        self.register_buffer("weight_t", codes.t().contiguous())
        self.register_buffer("weight_scale", scales.reshape(-1).to(torch.float32))
        if bias is not None:
            self.register_buffer("bias", bias.detach())
        else:
            self.bias = None

    @classmethod
    def from_linear(cls, linear: nn.Linear) -> "W8A8Linear":
        """Quantize a float Linear's weight (symmetric, per output channel, 8 bits) into a W8A8Linear.

        The same float32 arithmetic as rtn (max|W| / 127, then round half to even), in numpy: a model
        has dozens of small layers, and per-op torch dispatch made loading several times slower than
        loading fp32 weights.
        """
        w = linear.weight.detach().to("cpu", torch.float32).numpy()
        scale = np.maximum(np.abs(w).max(axis=1), np.float32(SCALE_EPS)) / np.float32(127)
        codes = np.rint(w / scale[:, None]).clip(-127, 127).astype(np.int8)
        bias = None if linear.bias is None else linear.bias.detach()
        out = cls(torch.from_numpy(codes), torch.from_numpy(scale), bias)
        return out if linear.weight.device.type == "cpu" else out.to(linear.weight.device)

    @classmethod
    def from_quantized(cls, qw: QuantizedWeight, bias: torch.Tensor | None) -> "W8A8Linear":
        """A W8A8Linear straight from 8-bit symmetric per-channel codes (w8a8's own `quantize_weight`
        form, stored codes c in [0, 254] with zero point 127): the int8 codes are c - 127, the scales
        are the stored ones. Gives the layer `from_linear` gives for the dequantized weight, without
        re-quantizing it (the artifact loader's fast path)."""
        if qw.bits != 8 or not qw.symmetric or qw.group_size is not None:
            raise ConfigError("W8A8Linear needs 8-bit symmetric per-channel codes")
        codes = (qw.codes.cpu().numpy().astype(np.int16) - 127).astype(np.int8)
        out = cls(torch.from_numpy(codes), qw.scales.reshape(-1), bias)
        return out if qw.codes.device.type == "cpu" else out.to(qw.codes.device)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        x2 = x.reshape(-1, self.in_features)
        ste = torch.is_grad_enabled() and x.requires_grad
        with torch.no_grad():  # the integer path has no gradient (and rounds in place)
            codes, sx = quantize_activations(x2.float())
            acc = int8_matmul(codes, self.weight_t)
            y = acc.to(torch.float32)
            y.mul_(self.weight_scale)
            y = torch.addcmul(self.bias.float(), y, sx) if self.bias is not None else y.mul_(sx)
        if ste:
            # Straight-through estimator for the gradient planner: the activation rounding has zero
            # gradient almost everywhere, so the gradient is that of the dequantized float product
            # (x @ W_deq^T); the value added is exactly zero, so y is unchanged bit for bit.
            lin = x2.float() @ (self.weight_t.float() * self.weight_scale)
            y = y + (lin - lin.detach())
        return y.to(x.dtype).reshape(*shape[:-1], self.out_features)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, bias={self.bias is not None}"


_RTN = RTN()
_RTN_OPTIONS = {"group_size": None, "symmetric": True}


def quantize_weight(weight: torch.Tensor) -> QuantizedWeight:
    """w8a8's weight codes: exactly rtn at 8 bits, symmetric, per output channel."""
    return _RTN.quantize(weight, 8, _RTN_OPTIONS)


class W8A8:
    """The `w8a8` method: rtn int8 weight codes, plus the int8 execution path (`finalize`)."""

    name = "w8a8"

    def canonical_options(self, options: Mapping[str, Any]) -> dict[str, Any]:
        opts = dict(options)
        for k, v in opts.items():
            if k not in _RTN_OPTIONS or v != _RTN_OPTIONS[k]:
                raise ConfigError(
                    "method 'w8a8' takes no options (weights: symmetric, per output channel; activations: "
                    f"dynamic per token), got {k} = {v!r}"
                )
        return dict(_RTN_OPTIONS)

    def quantize(
        self, weight: torch.Tensor, bits: int, options: Mapping[str, Any], *, calib: Any = None
    ) -> QuantizedWeight:
        if bits != 8:
            raise ConfigError(f"w8a8 quantizes layers to 8 bits only, not {bits}; keep other layers at 16 or 32")
        self.canonical_options(options)
        return quantize_weight(weight)

    def build_layer(self, qw: QuantizedWeight, bias: torch.Tensor | None) -> nn.Module | None:
        """The run-time module of one packed layer, built from its codes (or None to leave the layer a
        dequantized float Linear): used by `load_artifact`, so loading never round-trips through floats."""
        if qw.bits != 8 or not qw.symmetric or qw.group_size is not None:
            return None
        return W8A8Linear.from_quantized(qw, bias)

    @torch.no_grad()
    def finalize(
        self, model: nn.Module, resolved: Any, qweights: Mapping[str, QuantizedWeight] | None = None
    ) -> nn.Module:
        """Swap the 8-bit Linear layers of `model` (in place) for W8A8Linear; returns the model.

        model: a fake-quantized copy. qweights: the layers' codes where the caller has them
        (`apply_variant` always does); other layers are re-quantized from their weights, which
        already equal their dequantized codes, so that gives the same codes back (and scales equal
        up to the rounding of max|W| / 127). Layers that are W8A8Linear already (built by the
        artifact loader) are left as they are.
        """
        for name, bits in resolved.bitmap.items():
            if bits != 8:
                continue
            parent_name, _, leaf = name.rpartition(".")
            parent = model.get_submodule(parent_name) if parent_name else model
            lin = getattr(parent, leaf)
            if isinstance(lin, W8A8Linear):
                continue
            if not isinstance(lin, nn.Linear):
                raise ConfigError(f"w8a8: {name} is not a Linear layer")
            if qweights is not None and name in qweights:
                layer = W8A8Linear.from_quantized(qweights[name], lin.bias)
            else:
                layer = W8A8Linear.from_linear(lin)
            setattr(parent, leaf, layer)
        if next(model.parameters(), torch.empty(0)).device.type == "cpu":
            # probe the int8 kernel at these layers' shapes before the first rollout needs it
            prepare_int_mm([(m.in_features, m.out_features) for m in model.modules() if isinstance(m, W8A8Linear)])
        return model


register_method(W8A8())


def count_w8a8_layers(model: nn.Module) -> int:
    """Number of W8A8Linear modules in a model (0 for a float model)."""
    return sum(isinstance(m, W8A8Linear) for m in model.modules())


__all__ = [
    "INT_MM_CPU",
    "W8A8",
    "W8A8Linear",
    "count_w8a8_layers",
    "int8_matmul",
    "prepare_int_mm",
    "quantize_activations",
    "quantize_weight",
    "uses_int_mm",
]
