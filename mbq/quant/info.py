"""Descriptors of a resolved variant for the registry, the importer and the report."""

from __future__ import annotations

from torch import nn

from mbq.quant.size import size_report
from mbq.quant.variants import ResolvedVariant, list_variant_names, resolve_variant
from mbq.records import VariantInfo


def aliases_of(resolved: ResolvedVariant, model: nn.Module) -> tuple[str, ...]:
    """The other registered names of the same configuration on this model (same content hash)."""
    out = []
    for n in list_variant_names():
        if n != resolved.name and resolve_variant(n, model).content_hash == resolved.content_hash:
            out.append(n)
    return tuple(out)


def variant_info(resolved: ResolvedVariant, model: nn.Module, disk_bytes: int | None = None) -> VariantInfo:
    """mbq.records.VariantInfo of `resolved` on `model` (meta device fine): paper-convention size_mib,
    the derived descriptors and the aliases. disk_bytes: the real artifact size, when one exists."""
    rep = size_report(model, resolved)
    return VariantInfo(
        name=resolved.name,
        content_hash=resolved.content_hash,
        family=resolved.family,
        encoder_bits=resolved.encoder_bits,
        predictor_bits=resolved.predictor_bits,
        retention_pct=resolved.retention_pct,
        retention_order=resolved.retention_order,
        size_mib=rep.total_mib,
        disk_bytes=disk_bytes,
        aliases=aliases_of(resolved, model),
    )
