"""Results imported from other pipelines (external sources), kept apart from mbq's own runs."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any, Sequence

import sqlalchemy as sa
from sqlmodel import select

from mbq.errors import RegistryError
from mbq.records import EpisodeRecord, RunRecord, VariantInfo
from mbq.registry.connection import Store
from mbq.registry.tables import (EpisodeRow, ExternalEpisodeRow, ExternalRunRow, ExternalSourceRow,
                                 ExternalVariantRow, VariantRow)
from mbq.registry.util import _finite_or_none, _finite_signals, _json, _source_name, utcnow


class External(Store):
    """Import of outcomes from other pipelines, and the list of sources."""

    def import_external(
        self,
        source: str,
        episodes: Sequence[EpisodeRecord],
        runs: Sequence[RunRecord] = (),
        variants: Sequence[VariantInfo] = (),
        *,
        file_hash: str | None = None,
        path: str | None = None,
        replace: bool = False,
        notes: dict[str, Any] | None = None,
    ) -> ImportSummary:
        """Store outcomes from another pipeline as the external source `source`, in one transaction.

        Every record's variant must be among `variants` (matched by content hash) or already stored.
        Rows are keyed (source, variant hash, budget, seed[, episode]): a repeated key (e.g. two alias
        names of one configuration for the same unit) keeps the first occurrence in the given order and
        is counted in `ImportSummary.duplicates_dropped`. Importing the same content again (same
        file_hash, by default a hash of the records) changes nothing; different content under a name
        already stored needs replace=True, which swaps the old rows for the new ones.
        """
        name = _source_name(source)
        if file_hash is None:
            file_hash = _records_hash(episodes, runs, variants)
        known = {v.content_hash: v for v in variants}
        replaced = False
        with self.session() as s:
            src = s.exec(select(ExternalSourceRow).where(ExternalSourceRow.name == name)).first()
            if src is not None:
                if src.file_hash == file_hash:
                    return ImportSummary(source=name, already_imported=True)
                if not replace:
                    raise RegistryError(
                        f"source {name!r} was already imported from other content (hash {src.file_hash[:12]}); "
                        "import under another name or replace it"
                    )
                replaced = True
                for table in (ExternalEpisodeRow, ExternalRunRow, ExternalVariantRow):
                    s.exec(sa.delete(table).where(table.source_id == src.id))
                src.file_hash, src.path, src.imported_at = file_hash, path, utcnow()
                src.notes_json = _json(notes or {})
                s.add(src)
            else:
                src = ExternalSourceRow(name=name, file_hash=file_hash, path=path, notes_json=_json(notes or {}))
                s.add(src)
            s.flush()

            ids: dict[str, int] = {}

            def variant_id(content_hash: str, shown: str) -> int:
                if content_hash in ids:
                    return ids[content_hash]
                row = s.exec(select(VariantRow).where(VariantRow.content_hash == content_hash)).first()
                info = known.get(content_hash)
                if row is None:
                    if info is None:
                        raise RegistryError(
                            f"import {name!r}: variant {shown!r} ({content_hash[:12]}) is neither stored nor "
                            "among the imported variants"
                        )
                    row = VariantRow(
                        content_hash=content_hash,
                        name=info.name,
                        aliases_json=_json(sorted(set(info.aliases) - {info.name})),
                        family=info.family,
                        encoder_bits=info.encoder_bits,
                        predictor_bits=info.predictor_bits,
                        retention_pct=info.retention_pct,
                        retention_order=info.retention_order,
                    )
                    s.add(row)
                    s.flush()
                new_names = {shown} | (set(info.aliases) | {info.name} if info else set())
                extra = sorted(new_names - {row.name} - set(row.aliases))
                if extra:
                    row.aliases_json = _json(sorted(set(row.aliases) | set(extra)))
                    s.add(row)
                if info is not None:
                    s.add(
                        ExternalVariantRow(
                            source_id=src.id, variant_id=row.id, name=info.name, size_mib=info.size_mib, disk_bytes=info.disk_bytes
                        )
                    )
                ids[content_hash] = row.id
                return row.id

            for info in variants:
                variant_id(info.content_hash, info.name)
            seen_ep: set[tuple] = set()
            n_ep = dup_ep = 0
            for r in episodes:
                vid = variant_id(r.variant_hash, r.variant)
                key = (vid, r.budget, r.seed, r.episode)
                if key in seen_ep:
                    dup_ep += 1
                    continue
                seen_ep.add(key)
                s.add(
                    ExternalEpisodeRow(
                        source_id=src.id,
                        variant_id=vid,
                        variant_name=r.variant,
                        budget=r.budget,
                        seed=r.seed,
                        episode=r.episode,
                        success=bool(r.success),
                        init_dist=float(r.init_dist),
                        final_dist=_finite_or_none(r.final_dist),
                        signals_json=_json(_finite_signals(r.signals)),
                    )
                )
                n_ep += 1
            seen_run: set[tuple] = set()
            n_run = dup_run = 0
            for r in runs:
                vid = variant_id(r.variant_hash, r.variant)
                key = (vid, r.budget, r.seed)
                if key in seen_run:
                    dup_run += 1
                    continue
                seen_run.add(key)
                s.add(
                    ExternalRunRow(
                        source_id=src.id,
                        variant_id=vid,
                        variant_name=r.variant,
                        budget=r.budget,
                        seed=r.seed,
                        n_episodes=r.n_episodes,
                        success_rate=r.success_rate,
                        mean_final_dist=_finite_or_none(r.mean_final_dist),
                        size_mib=_finite_or_none(r.size_mib),
                        signals_json=_json(_finite_signals(r.signals)),
                    )
                )
                n_run += 1
        return ImportSummary(
            source=name,
            episodes=n_ep,
            runs=n_run,
            variants=len(ids),
            duplicates_dropped=dup_ep + dup_run,
            replaced=replaced,
        )

    def sources(self) -> list[str]:
        """Sources with results: "mbq" when this registry has planned episodes, then "import:<name>" per import."""
        with self.read() as s:
            out = ["mbq"] if s.exec(select(EpisodeRow.id).limit(1)).first() is not None else []
            out += [f"import:{n}" for n in s.exec(select(ExternalSourceRow.name).order_by(ExternalSourceRow.name))]
        return out


@dataclass(frozen=True)
class ImportSummary:
    """What `Registry.import_external` stored."""

    source: str
    episodes: int = 0
    runs: int = 0
    variants: int = 0
    duplicates_dropped: int = 0
    already_imported: bool = False
    replaced: bool = False
    notes: dict[str, Any] = field(default_factory=dict)



def _records_hash(episodes: Sequence[EpisodeRecord], runs: Sequence[RunRecord], variants: Sequence[VariantInfo]) -> str:
    h = hashlib.sha256()
    for group in (episodes, runs, variants):
        for r in group:
            h.update(repr(r).encode())
        h.update(b"|")
    return h.hexdigest()

