"""Models, variants and their sizes, budgets, sensitivity measurements, goal sets and goals."""

from __future__ import annotations

import hashlib
import json
from typing import Any, Iterable, Sequence

from sqlmodel import select

from mbq import __version__
from mbq.errors import IntegrityError, RegistryError, UnknownNameError
from mbq.records import match_name
from mbq.registry.connection import Store
from mbq.registry.records import GoalInfo, GoalSetInfo, StoredVariant
from mbq.registry.tables import BudgetRow, GoalRow, GoalSetRow, ModelRow, SensitivityRow, VariantRow, VariantSizeRow
from mbq.registry.util import _json


class Catalog(Store):
    """What runs refer to: models, variants, budgets, goal sets (and sensitivity measurements)."""

    def upsert_model(self, name: str, weight_hash: str, path: str | None = None, config: dict | None = None) -> int:
        """The id of the model with this weight hash, recording it first if new.

        The registry names a model by its weights, so a checkpoint whose weights are registered with
        another config (a setting both record, such as frameskip or the task, differs) is refused
        rather than counted as the registered model.
        """
        with self.session() as s:
            row = s.exec(select(ModelRow).where(ModelRow.weight_hash == weight_hash)).first()
            if row is None:
                row = ModelRow(name=name, weight_hash=weight_hash, path=path, config_json=_json(config or {}))
                s.add(row)
                s.flush()
            elif config:
                differ = _config_differences(json.loads(row.config_json or "{}"), json.loads(_json(config)))
                if differ:
                    raise IntegrityError(
                        f"model {name!r} has the weights of registered model {row.name!r} "
                        f"({weight_hash[:12]}) but another config ({', '.join(differ)} differ); "
                        "the registry tells models apart by their weights: use another registry (--db) for it"
                    )
            return row.id

    def upsert_variant(
        self,
        content_hash: str,
        name: str,
        *,
        bitmap: dict | None = None,
        method: str = "rtn",
        options: dict | None = None,
        family: str = "custom",
        encoder_bits: int | None = None,
        predictor_bits: int | None = None,
        retention_pct: int | None = None,
        retention_order: str | None = None,
        config: dict | None = None,
    ) -> int:
        """The id of the variant with this content hash; a new name for it is added as an alias."""
        with self.session() as s:
            row = s.exec(select(VariantRow).where(VariantRow.content_hash == content_hash)).first()
            if row is None:
                row = VariantRow(
                    content_hash=content_hash,
                    name=name,
                    bitmap_json=_json(bitmap or {}),
                    method=method,
                    options_json=_json(options or {}),
                    family=family,
                    encoder_bits=encoder_bits,
                    predictor_bits=predictor_bits,
                    retention_pct=retention_pct,
                    retention_order=retention_order,
                    config_json=_json(config or {}),
                )
                s.add(row)
                s.flush()
            elif name != row.name and name not in row.aliases:
                row.aliases_json = _json(sorted(set(row.aliases) | {name}))
                s.add(row)
            return row.id

    def store_sensitivity(self, model_id: int, key_hash: str, settings: dict, result: dict,
                          seconds: float | None = None) -> int:
        """Record a sensitivity measurement (model x settings); an existing one with the key is kept."""
        with self.session() as s:
            row = s.exec(select(SensitivityRow).where(SensitivityRow.key_hash == key_hash)).first()
            if row is None:
                row = SensitivityRow(model_id=model_id, key_hash=key_hash, settings_json=_json(settings),
                                     result_json=_json(result), seconds=seconds, code_version=__version__)
                s.add(row)
                s.flush()
            return row.id

    def find_sensitivity(self, key_hash: str) -> dict | None:
        """The stored result JSON of the sensitivity measurement with this key, or None."""
        with self.read() as s:
            row = s.exec(select(SensitivityRow).where(SensitivityRow.key_hash == key_hash)).first()
            return None if row is None else json.loads(row.result_json)

    def set_variant_size(
        self,
        variant_id: int,
        model_id: int,
        *,
        size_mib: float | None,
        groups: dict[str, float] | None = None,
        disk_bytes: int | None = None,
        artifact_path: str | None = None,
    ) -> None:
        """Record (or update) the sizes of a variant applied to a model."""
        with self.session() as s:
            row = s.exec(
                select(VariantSizeRow).where(VariantSizeRow.variant_id == variant_id, VariantSizeRow.model_id == model_id)
            ).first()
            if row is None:
                row = VariantSizeRow(variant_id=variant_id, model_id=model_id)
            row.size_mib = size_mib
            row.groups_json = _json(groups or {})
            if disk_bytes is not None:
                row.disk_bytes = disk_bytes
            if artifact_path is not None:
                row.artifact_path = artifact_path
            s.add(row)

    def model_paths(self) -> dict[str, str]:
        """Recorded model name -> checkpoint path (the most recent model of each name with a path)."""
        with self.read() as s:
            return {m.name: m.path for m in s.exec(select(ModelRow).order_by(ModelRow.id)) if m.path}

    def model_hashes(self) -> dict[str, tuple[str, str]]:
        """Recorded weight hash -> (model name, checkpoint path), for models with a path (a hash prefix
        names a model wherever a name does)."""
        with self.read() as s:
            return {m.weight_hash: (m.name, m.path) for m in s.exec(select(ModelRow).order_by(ModelRow.id)) if m.path}

    def variant_name(self, variant_id: int) -> str:
        with self.read() as s:
            row = s.get(VariantRow, variant_id)
            if row is None:
                raise RegistryError(f"variant {variant_id} is not in registry {self.path}")
            return row.name

    def find_variant(self, name_or_hash: str) -> StoredVariant:
        """A stored variant by display name, alias, or unique content-hash prefix (`mbq.records.match_name`)."""
        with self.read() as s:
            rows = [StoredVariant.of(r) for r in s.exec(select(VariantRow).order_by(VariantRow.id))]
        hits = match_name(name_or_hash, rows, lambda v: v.names, lambda v: v.content_hash)
        if len(hits) == 1 or (hits and name_or_hash in hits[0].names):
            return hits[0]
        raise UnknownNameError("variant", name_or_hash, sorted(r.name for r in rows), "variants stored in the registry")

    def upsert_budget(self, name: str, fields: dict[str, Any], content_hash: str | None = None) -> int:
        """The id of the budget (identity: content_hash of its settings, by default a hash of `fields`).

        Other settings under a stored name, or stored settings under a new name, are refused: results
        are grouped by budget name, so one name must mean one setting.
        """
        content_hash = content_hash or hashlib.sha256(_json(fields).encode()).hexdigest()
        with self.session() as s:
            row = s.exec(select(BudgetRow).where(BudgetRow.name == name)).first()
            if row is not None:
                if row.content_hash != content_hash:
                    raise RegistryError(
                        f"budget {name!r} is already stored with other settings ({row.fields_json}); "
                        "give the new budget another name"
                    )
                return row.id
            other = s.exec(select(BudgetRow).where(BudgetRow.content_hash == content_hash)).first()
            if other is not None:
                raise RegistryError(
                    f"budget {name!r} has the same settings as the stored budget {other.name!r}; use that name"
                )
            row = BudgetRow(name=name, content_hash=content_hash, fields_json=_json(fields))
            s.add(row)
            s.flush()
            return row.id

    # -- goals -----------------------------------------------------------------------------------

    def goal_set(self, name: str) -> GoalSetInfo | None:
        """The goal set of this name, or None."""
        with self.read() as s:
            row = s.exec(select(GoalSetRow).where(GoalSetRow.name == name)).first()
            return None if row is None else GoalSetInfo.of(row)

    def goal_set_names(self) -> list[str]:
        with self.read() as s:
            return sorted(s.exec(select(GoalSetRow.name)))

    def add_goals(
        self, name: str, env: str, layout: dict, sampler: str, goals: Iterable[dict[str, Any]]
    ) -> tuple[int, int]:
        """Store goals of a goal set (created if new), keeping every goal already stored unchanged.

        goals: dicts with seed, episode, start_x, start_y, goal_x, goal_y, layout, init_dist, and for
        worlds with longer states optionally start_state and goal_state (sequences of floats).
        Returns (added, already_there).
        """
        added = existing = 0
        with self.session() as s:
            gs = s.exec(select(GoalSetRow).where(GoalSetRow.name == name)).first()
            if gs is None:
                gs = GoalSetRow(name=name, env=env, layout_json=_json(layout), sampler=sampler)
                s.add(gs)
                s.flush()
            elif gs.env != env or json.loads(gs.layout_json) != layout:
                raise RegistryError(
                    f"goal set {name!r} exists for env {gs.env} with layout {gs.layout_json}; "
                    "choose another --name for a different environment or layout"
                )
            have = {(g.seed, g.episode) for g in s.exec(select(GoalRow).where(GoalRow.goal_set_id == gs.id))}
            for g in goals:
                if (g["seed"], g["episode"]) in have:
                    existing += 1
                    continue
                s.add(
                    GoalRow(
                        goal_set_id=gs.id,
                        seed=g["seed"],
                        episode=g["episode"],
                        start_x=g["start_x"],
                        start_y=g["start_y"],
                        goal_x=g["goal_x"],
                        goal_y=g["goal_y"],
                        layout_json=_json(g.get("layout", layout)),
                        init_dist=g["init_dist"],
                        start_json=None if g.get("start_state") is None else _json([float(v) for v in g["start_state"]]),
                        goal_json=None if g.get("goal_state") is None else _json([float(v) for v in g["goal_state"]]),
                    )
                )
                have.add((g["seed"], g["episode"]))
                added += 1
        return added, existing

    def goal(self, goal_id: int) -> GoalInfo:
        """The stored goal with this id (RegistryError when there is none)."""
        with self.read() as s:
            row = s.get(GoalRow, goal_id)
            if row is None:
                raise RegistryError(f"goal {goal_id} is not in registry {self.path}")
            gs = s.get(GoalSetRow, row.goal_set_id)
            return GoalInfo.of(row, json.loads(gs.layout_json or "{}") if gs is not None else {})

    def goals(self, name: str, seeds: Sequence[int] | None = None, episodes: int | None = None) -> list[GoalInfo]:
        """Stored goals of a goal set, ordered by (seed, episode); optionally only some seeds / the first N."""
        with self.read() as s:
            gs = s.exec(select(GoalSetRow).where(GoalSetRow.name == name)).first()
            if gs is None:
                raise UnknownNameError("goal set", name, sorted(s.exec(select(GoalSetRow.name))), "make one with `mbq goals`")
            q = select(GoalRow).where(GoalRow.goal_set_id == gs.id)
            if seeds is not None:
                q = q.where(GoalRow.seed.in_(list(seeds)))
            if episodes is not None:
                q = q.where(GoalRow.episode < episodes)
            layout = json.loads(gs.layout_json or "{}")
            return [GoalInfo.of(g, layout) for g in s.exec(q.order_by(GoalRow.seed, GoalRow.episode))]


def _config_differences(stored: dict, given: dict, prefix: str = "") -> list[str]:
    """Dotted names of the settings both configs record with different values (a setting only one
    records, as when a later mbq adds one, is no difference; nor is the preset's name, a label)."""
    out: list[str] = []
    for k in sorted(set(stored) & set(given) - ({"name"} if not prefix else set())):
        a, b = stored[k], given[k]
        if isinstance(a, dict) and isinstance(b, dict):
            out += _config_differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}")
    return out
