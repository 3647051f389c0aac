"""Read queries about runs: summaries with names and counts, lookup by reference, a run's stored episodes."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Sequence

import sqlalchemy as sa
from sqlmodel import select

from mbq.errors import RegistryError, UnknownNameError
from mbq.records import budget_planner, budget_rules, match_name
from mbq.registry.connection import Store
from mbq.registry.filters import variant_matcher
from mbq.registry.records import EpisodeDetail, EpisodeInfo, GoalInfo, RunInfo
from mbq.registry.tables import (BudgetRow, EpisodeRow, EpisodeSignalRow, GoalRow, GoalSetRow, ModelRow, RunRow,
                                 RunSignalRow, VariantRow)


class Queries(Store):
    """Runs listed with their names, found by reference, and their stored episodes."""

    def run_summaries(
        self,
        *,
        variant: str | None = None,
        budget: str | None = None,
        state: str | None = None,
        run_ids: Sequence[int] | None = None,
    ) -> list[RunSummary]:
        """Runs with their names and episode counts, for `mbq runs list/show` and the plan summary."""
        with self.read() as s:
            q = (
                select(RunRow, VariantRow, BudgetRow, ModelRow, GoalSetRow)
                .join(VariantRow, VariantRow.id == RunRow.variant_id)
                .join(BudgetRow, BudgetRow.id == RunRow.budget_id)
                .join(ModelRow, ModelRow.id == RunRow.model_id)
                .join(GoalSetRow, GoalSetRow.id == RunRow.goal_set_id)
            )
            if budget is not None:
                q = q.where(BudgetRow.name == budget)
            if state is not None:
                q = q.where(RunRow.state == state)
            if run_ids is not None:
                q = q.where(RunRow.id.in_(list(run_ids)))
            rows = list(s.exec(q.order_by(RunRow.id)))
            vmatch = variant_matcher(s, None if variant is None else [variant], strict=False)
            stats = {
                rid: (n, succ, fd, wt)
                for rid, n, succ, fd, wt in s.exec(
                    select(
                        EpisodeRow.run_id,
                        sa.func.count(EpisodeRow.id),
                        sa.func.sum(sa.cast(EpisodeRow.success, sa.Integer)),
                        sa.func.avg(EpisodeRow.final_dist),
                        sa.func.avg(EpisodeRow.wall_time_s),
                    ).group_by(EpisodeRow.run_id)
                )
            }
        out = []
        for run, var, bud, model, gs in rows:
            if variant is not None and not vmatch(var.id):
                continue
            n, succ, fd, wt = stats.get(run.id, (0, 0, None, None))
            out.append(
                RunSummary(
                    run=RunInfo.of(run),
                    variant=var.name,
                    variant_hash=var.content_hash,
                    aliases=var.aliases,
                    budget=bud.name,
                    model=model.name,
                    model_hash=model.weight_hash,
                    goal_set=gs.name,
                    n_done=n,
                    n_success=int(succ or 0),
                    mean_final_dist=fd,
                    mean_wall_time_s=wt,
                    budget_rules=budget_rules(json.loads(bud.fields_json or "{}")),
                    budget_renamed_from=bud.renamed_from,
                    budget_planner=budget_planner(json.loads(bud.fields_json or "{}")),
                )
            )
        return out

    def find_run(self, ref: str) -> RunSummary:
        """A run by id or by 'variant/budget/seed' (variant by name, alias or hash prefix)."""
        ref = ref.strip()
        if ref.isdigit():
            hits = self.run_summaries(run_ids=[int(ref)])
        else:
            parts = ref.split("/")
            if len(parts) != 3 or not parts[2].lstrip("-").isdigit():
                raise UnknownNameError(
                    "run", ref, self._run_refs(), "give a run id or variant/budget/seed, e.g. fp32/bA/1"
                )
            hits = [r for r in self.run_summaries(variant=parts[0], budget=parts[1]) if r.run.seed == int(parts[2])]
        if not hits:
            raise UnknownNameError("run", ref, self._run_refs())
        if len(hits) > 1:
            ids = ", ".join(f"{h.run.id} (model {h.model}, goals {h.goal_set})" for h in hits)
            raise RegistryError(f"run {ref!r} is ambiguous: runs {ids}; give the run id")
        return hits[0]

    def _run_refs(self) -> list[str]:
        return [f"{r.run.id}={r.variant}/{r.budget}/{r.run.seed}" for r in self.run_summaries()]

    def episode_rows(self, run_id: int) -> list[tuple[EpisodeInfo, dict[str, float]]]:
        """The stored episodes of a run, ordered by index, each with its signals."""
        with self.read() as s:
            eps = list(s.exec(select(EpisodeRow).where(EpisodeRow.run_id == run_id).order_by(EpisodeRow.episode)))
            sig: dict[int, dict[str, float]] = {}
            for r in s.exec(
                select(EpisodeSignalRow)
                .join(EpisodeRow, EpisodeRow.id == EpisodeSignalRow.episode_id)
                .where(EpisodeRow.run_id == run_id)
            ):
                sig.setdefault(r.episode_id, {})[r.name] = r.value
        return [(EpisodeInfo.of(e), sig.get(e.id, {})) for e in eps]

    def episode_details(
        self,
        *,
        budget: str | None = None,
        variant: str | None = None,
        goal_set: str | None = None,
        model: str | None = None,
    ) -> list[EpisodeDetail]:
        """Every stored episode of mbq's own runs with its run, names, goal and signals, in storage order.

        budget, goal_set: names; variant: a name, alias or content-hash prefix; model: a name or weight-hash
        prefix (`mbq.records.match_name`; an unknown one matches nothing).
        """
        with self.read() as s:
            q = (
                select(EpisodeRow, RunRow, VariantRow, BudgetRow, ModelRow, GoalSetRow, GoalRow)
                .join(RunRow, RunRow.id == EpisodeRow.run_id)
                .join(VariantRow, VariantRow.id == RunRow.variant_id)
                .join(BudgetRow, BudgetRow.id == RunRow.budget_id)
                .join(ModelRow, ModelRow.id == RunRow.model_id)
                .join(GoalSetRow, GoalSetRow.id == RunRow.goal_set_id)
                .join(GoalRow, GoalRow.id == EpisodeRow.goal_id)
            )
            if budget is not None:
                q = q.where(BudgetRow.name == budget)
            if goal_set is not None:
                q = q.where(GoalSetRow.name == goal_set)
            if model is not None:
                models = match_name(model, s.exec(select(ModelRow)), lambda m: (m.name,), lambda m: m.weight_hash)
                q = q.where(RunRow.model_id.in_([m.id for m in models]))
            vmatch = variant_matcher(s, None if variant is None else [variant], strict=False)
            rows = [r for r in s.exec(q) if vmatch(r[2].id)]
            signals: dict[int, dict[str, float]] = {}
            for r in s.exec(select(EpisodeSignalRow)):
                signals.setdefault(r.episode_id, {})[r.name] = r.value
        return [
            EpisodeDetail(
                run=RunInfo.of(run), model=mod.name, model_hash=mod.weight_hash, variant=var.name,
                variant_hash=var.content_hash, budget=bud.name, budget_hash=bud.content_hash,
                budget_settings=json.loads(bud.fields_json or "{}"), goal_set=gs.name,
                goal=GoalInfo.of(goal, json.loads(gs.layout_json or "{}")), episode=EpisodeInfo.of(ep),
                signals=signals.get(ep.id, {}), env=gs.env,
            )
            for ep, run, var, bud, mod, gs, goal in rows
        ]

    def run_signals(self, run_id: int) -> dict[str, float]:
        with self.read() as s:
            return {r.name: r.value for r in s.exec(select(RunSignalRow).where(RunSignalRow.run_id == run_id))}

    # -- records for statistics and the report (the contract others code against) ------------------


@dataclass(frozen=True)
class RunSummary:
    """A run with the names it refers to and what is stored of it."""

    run: RunInfo
    variant: str
    variant_hash: str
    budget: str
    model: str
    model_hash: str
    goal_set: str
    n_done: int
    n_success: int
    mean_final_dist: float | None
    mean_wall_time_s: float | None
    aliases: tuple[str, ...] = ()
    budget_rules: str = ""  # "success_at/oracle_stop" of its budget
    budget_renamed_from: str | None = None  # the budget's name before migration budget_rules
    budget_planner: str = "cem"  # its planner and non-default planner settings (mbq.records.budget_planner)

    @property
    def ref(self) -> str:
        return f"{self.variant}/{self.budget}/{self.run.seed}"

    @property
    def success_rate(self) -> float | None:
        return self.n_success / self.n_done if self.n_done else None
