"""Model size under the paper's convention, per module group, plus exact packed-payload bytes.

Paper convention (study-protocol.md): MiB = [sum over the state dict (parameters and persistent
buffers, a tensor shared by several names counted once) of numel * element size, where each quantized
Linear of weight O x I counts round(O*I*b/8) bytes of codes + 4*O bytes of float32 scales (+ its bias
at full precision) instead of 4*O*I bytes] / 2^20. Full-precision tensors count their element size
(4 for float32); under `fp16` (or a layer at width 16) floats count 2 bytes: the true half size.
Extensions for options the paper did not use, stated so they can be checked: per-group scales count
4 bytes per (row, group); asymmetric zero points count b bits each (round(O*G*b/8) bytes), which is
how the artifact packs them.

`payload_bytes` is exact tensor data as `artifact.py` writes it (ceil instead of round, zero points
packed); the file on disk adds only the safetensors header, so `ArtifactInfo.disk_bytes` is
payload + header. Everything here reads names, shapes and dtypes only, so it works on meta models.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from mbq.quant.apply import _check_layers, float_width
from mbq.quant.groups import GROUPS, group_of
from mbq.quant.methods import INT_BITS, n_groups
from mbq.quant.pack import packed_nbytes
from mbq.quant.variants import ResolvedVariant

MIB = 2**20


@dataclass(frozen=True)
class GroupSize:
    """Size of one module group: paper-convention bytes, exact payload bytes, state-dict values."""

    paper_bytes: int
    payload_bytes: int
    numel: int
    n_quantized: int  # Linear layers at 2..8 bits

    @property
    def paper_mib(self) -> float:
        return self.paper_bytes / MIB


@dataclass(frozen=True)
class SizeReport:
    """Sizes of a model under a variant. groups: group -> GroupSize (only groups present)."""

    variant: str
    content_hash: str
    groups: dict[str, GroupSize] = field(default_factory=dict)
    disk_bytes: int | None = None  # real bytes of the written artifact, when there is one

    @property
    def paper_bytes(self) -> int:
        return sum(g.paper_bytes for g in self.groups.values())

    @property
    def payload_bytes(self) -> int:
        return sum(g.payload_bytes for g in self.groups.values())

    @property
    def numel(self) -> int:
        return sum(g.numel for g in self.groups.values())

    @property
    def total_mib(self) -> float:
        """Whole model, paper convention, MiB."""
        return self.paper_bytes / MIB

    def mib(self, group: str) -> float:
        g = self.groups.get(group)
        return g.paper_mib if g else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "variant": self.variant,
            "content_hash": self.content_hash,
            "total_mib": self.total_mib,
            "paper_bytes": self.paper_bytes,
            "payload_bytes": self.payload_bytes,
            "disk_bytes": self.disk_bytes,
            "groups": {
                k: {"paper_mib": g.paper_mib, "paper_bytes": g.paper_bytes, "payload_bytes": g.payload_bytes,
                    "numel": g.numel, "n_quantized": g.n_quantized}
                for k, g in self.groups.items()
            },
        }


def quantized_weight_bytes(o: int, i: int, bits: int, options: dict | Any, *, paper: bool) -> int:
    """Bytes of one quantized O x I weight: codes + float32 scales (+ packed zero points).

    paper=True uses the paper's round(O*I*b/8); False the packed ceil.
    """
    gs = options.get("group_size")
    g = n_groups(i, gs)
    codes = round(o * i * bits / 8) if paper else packed_nbytes(o * i, bits)
    scales = 4 * o * g
    zeros = 0
    if not options.get("symmetric", True):
        zeros = round(o * g * bits / 8) if paper else packed_nbytes(o * g, bits)
    return codes + scales + zeros


def size_report(model: nn.Module, resolved: ResolvedVariant, disk_bytes: int | None = None) -> SizeReport:
    """Paper-convention and payload sizes per group of `model` (any device, meta included) under
    `resolved`. disk_bytes: the artifact's real size, passed through when known."""
    _check_layers(model, resolved)
    acc: dict[str, list[int]] = {g: [0, 0, 0, 0] for g in GROUPS}
    seen: set[int] = set()
    qweight_keys = {f"{n}.weight": (n, b) for n, b in resolved.bitmap.items() if b in INT_BITS}
    for key, t in model.state_dict(keep_vars=True).items():
        if id(t) in seen:
            continue
        seen.add(id(t))
        a = acc[group_of(key)]
        a[2] += t.numel()
        if key in qweight_keys:
            _, bits = qweight_keys[key]
            o, i = t.shape
            a[0] += quantized_weight_bytes(o, i, bits, resolved.options, paper=True)
            a[1] += quantized_weight_bytes(o, i, bits, resolved.options, paper=False)
            a[3] += 1
            continue
        if t.is_floating_point():
            es = 2 if float_width(key, resolved) == 16 else t.element_size()
        else:
            es = t.element_size()
        a[0] += t.numel() * es
        a[1] += t.numel() * es
    groups = {g: GroupSize(*v) for g, v in acc.items() if v[2] or v[0]}
    return SizeReport(resolved.name, resolved.content_hash, groups, disk_bytes)
