"""Weight-only int4 through torch's CPU kernel (`torch._weight_int4pack_mm_for_cpu`), for the
kernel probe (mbq.kernels.checks) and the DINO-WM episode cost (mbq.bench.episode) only.

Codes are asymmetric per group of GROUP input features along K (w ~= q * scale + zero, q in 0..15),
the layout the kernel takes: int32 codes (N, K) packed by `_convert_weight_to_int4pack_for_cpu`,
scales and zeros stacked as (K / GROUP, N, 2) with the zero point stored for codes centred on 8.
The kernel needs K to be a multiple of GROUP and N of 16, so a width such as DINO-WM's 404 is padded
with zero columns (and the activations with zero features) up to 416 along K, and with zero rows up to
416 along N (those outputs are cut off); the padding changes no product.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

GROUP = 32
N_MULTIPLE = 16


def available() -> bool:
    return hasattr(torch, "_weight_int4pack_mm_for_cpu") and hasattr(torch, "_convert_weight_to_int4pack_for_cpu")


def padded(k: int, multiple: int = GROUP) -> int:
    return -(-k // multiple) * multiple


def pack(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(packed codes, scales and zeros, the dequantized (N, K) weight it stands for) of a float weight (N, K)."""
    n, k = w.shape
    kp, npad = padded(k), padded(n, N_MULTIPLE)
    wp = F.pad(w.detach().float(), (0, kp - k, 0, npad - n))
    g = wp.reshape(npad, kp // GROUP, GROUP)
    lo, hi = g.amin(-1, keepdim=True), g.amax(-1, keepdim=True)
    scale = ((hi - lo) / 15).clamp(min=1e-8)
    q = ((g - lo) / scale).round().clamp(0, 15)
    deq = (q * scale + lo).reshape(npad, kp)[:n, :k]
    packed = torch._convert_weight_to_int4pack_for_cpu(q.to(torch.int32).reshape(npad, kp), 1)
    sz = torch.stack([scale.squeeze(-1).t(), (lo + 8 * scale).squeeze(-1).t()], -1).contiguous()
    return packed, sz, deq


def matmul(x: torch.Tensor, packed: torch.Tensor, sz: torch.Tensor, k: int, n: int) -> torch.Tensor:
    """x (M, k) times the packed (n, k) weight's transpose: (M, n), in x's dtype."""
    kp = padded(k)
    if kp != k:
        x = F.pad(x, (0, kp - k))
    y = torch._weight_int4pack_mm_for_cpu(x.contiguous(), packed, GROUP, sz.to(x.dtype))
    return y if y.shape[1] == n else y[:, :n]
