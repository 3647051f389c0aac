"""Filters shared by the registry's queries: variants and models by name (one matcher), sources, goal sets."""

from __future__ import annotations

from typing import Any, Callable, Sequence

from sqlmodel import Session, select

from mbq.errors import UnknownNameError
from mbq.records import match_name
from mbq.registry.tables import ExternalSourceRow, GoalSetRow, ModelRow, RunRow, VariantRow
from mbq.registry.util import _source_name


def variant_matcher(s: Session, names: Sequence[str] | None, strict: bool = True) -> Callable[[int], bool]:
    """A test of variant ids: those any of `names` names (`mbq.records.match_name`; all of them when
    `names` is empty). strict: an unknown name raises UnknownNameError (listing the stored names)
    instead of matching nothing."""
    if not names:
        return lambda vid: True
    rows = list(s.exec(select(VariantRow).order_by(VariantRow.id)))
    wanted: set[int] = set()
    for n in names:
        hit = [r.id for r in match_name(n, rows, lambda r: (r.name, *r.aliases), lambda r: r.content_hash)]
        if not hit and strict:
            raise UnknownNameError("variant", n, sorted(r.name for r in rows), "variants stored in the registry")
        wanted.update(hit)
    return lambda vid: vid in wanted

def external_rows(s: Session, table: Any, source: str | None, budgets: set[str], vmatch: Callable[[int], bool]) -> list:
    """(row, source, variant) of an imported table, filtered by source name, budgets and variants."""
    q = (
        select(table, ExternalSourceRow, VariantRow)
        .join(ExternalSourceRow, ExternalSourceRow.id == table.source_id)
        .join(VariantRow, VariantRow.id == table.variant_id)
    )
    if source is not None:
        q = q.where(ExternalSourceRow.name == _source_name(source))
    return [(row, src, var) for row, src, var in s.exec(q) if (not budgets or row.budget in budgets) and vmatch(var.id)]

def run_filters(s: Session, q: Any, model: str | None, goal_set: str | None) -> Any:
    if model is not None:
        ids = [m.id for m in match_name(model, s.exec(select(ModelRow)), lambda m: (m.name,), lambda m: m.weight_hash)]
        if not ids:
            raise UnknownNameError("model", model, sorted({m.name for m in s.exec(select(ModelRow))}))
        q = q.where(RunRow.model_id.in_(ids))
    if goal_set is not None:
        gs = s.exec(select(GoalSetRow).where(GoalSetRow.name == goal_set)).first()
        if gs is None:
            raise UnknownNameError("goal set", goal_set, sorted(s.exec(select(GoalSetRow.name))))
        q = q.where(RunRow.goal_set_id == gs.id)
    return q
