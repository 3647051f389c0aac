"""The records the statistics and the report read (the contract others code against), and provenance."""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Sequence

import sqlalchemy as sa
from sqlmodel import select

from mbq import __version__
from mbq.records import EpisodeRecord, RunRecord, VariantInfo, budget_rules, match_name
from mbq.registry.connection import Store
from mbq.registry.filters import external_rows, run_filters, variant_matcher
from mbq.registry.migrations import SCHEMA_VERSION
from mbq.registry.tables import (BudgetRow, EpisodeRow, EpisodeSignalRow, ExternalEpisodeRow, ExternalRunRow,
                                 ExternalSourceRow, ExternalVariantRow, GoalRow, GoalSetRow, ModelRow, RunRow,
                                 RunSignalRow, VariantRow, VariantSizeRow)
from mbq.registry.util import _as_set, _source_name, utcnow
from mbq.stats.signals import mean_signals


class Results(Store):
    """Episode and run records for `mbq.stats` and `mbq.report`, variant descriptions, provenance."""

    def episode_records(
        self,
        *,
        budget: str | Sequence[str] | None = None,
        variants: Sequence[str] | None = None,
        source: str | None = None,
        model: str | None = None,
        goal_set: str | None = None,
        noise_rep: int | None = 0,
    ) -> list[EpisodeRecord]:
        """Every stored episode as an EpisodeRecord, ordered by (source, budget, variant, seed, episode).

        budget: a name or names; variants: names, aliases or content hashes; source: "mbq" for this
        registry's own runs, "import:<name>" (or just the name) for one imported source, None for all.
        model and goal_set (names or hash) filter mbq's own runs. Records of different sources are never
        paired by the registry; a caller mixing sources should group by `record.source`. noise_rep: the
        planner-noise repetition of mbq's own runs (0, today's noise seed, by default; None for all).
        """
        out: list[EpisodeRecord] = []
        budgets = _as_set(budget)
        with self.read() as s:
            vmatch = variant_matcher(s, variants)
            if source in (None, "mbq"):
                q = (
                    select(EpisodeRow, RunRow, VariantRow, BudgetRow)
                    .join(RunRow, RunRow.id == EpisodeRow.run_id)
                    .join(VariantRow, VariantRow.id == RunRow.variant_id)
                    .join(BudgetRow, BudgetRow.id == RunRow.budget_id)
                )
                q = run_filters(s, q, model, goal_set)
                if noise_rep is not None:  # the statistics use one noise rep; `mbq stats variance` takes all
                    q = q.where(RunRow.noise_rep == noise_rep)
                rows = list(s.exec(q))
                sig: dict[int, dict[str, float]] = {}
                for r in s.exec(select(EpisodeSignalRow)):
                    sig.setdefault(r.episode_id, {})[r.name] = r.value
                for ep, run, var, bud in rows:
                    if budgets and bud.name not in budgets or not vmatch(var.id):
                        continue
                    rec = _episode_record(ep, var, bud.name, run.seed, sig.get(ep.id, {}), "mbq",
                                          budget_rules(json.loads(bud.fields_json or "{}")))
                    out.append(dataclasses.replace(rec, noise_rep=int(run.noise_rep)) if run.noise_rep else rec)
            if source != "mbq":
                for ep, src, var in external_rows(s, ExternalEpisodeRow, source, budgets, vmatch):
                    out.append(_episode_record(ep, var, ep.budget, ep.seed, json.loads(ep.signals_json), f"import:{src.name}"))
        out.sort(key=lambda r: (r.source, r.budget, r.variant, r.seed, r.noise_rep, r.episode))
        return out

    def run_records(
        self,
        *,
        budget: str | Sequence[str] | None = None,
        variants: Sequence[str] | None = None,
        source: str | None = None,
        model: str | None = None,
        goal_set: str | None = None,
        noise_rep: int | None = 0,
    ) -> list[RunRecord]:
        """One RunRecord per (variant, budget, seed) cell with at least one episode (filters as episode_records).

        For mbq's runs the signals are the per-episode means plus the run-level batch definitions
        (`batch_div_visual_emb`, `batch_div_proprio_emb`); imported runs carry what their source gave.
        """
        out: list[RunRecord] = []
        budgets = _as_set(budget)
        with self.read() as s:
            vmatch = variant_matcher(s, variants)
            if source in (None, "mbq"):
                q = (
                    select(RunRow, VariantRow, BudgetRow, VariantSizeRow)
                    .join(VariantRow, VariantRow.id == RunRow.variant_id)
                    .join(BudgetRow, BudgetRow.id == RunRow.budget_id)
                    .join(
                        VariantSizeRow,
                        sa.and_(VariantSizeRow.variant_id == RunRow.variant_id, VariantSizeRow.model_id == RunRow.model_id),
                        isouter=True,
                    )
                )
                q = run_filters(s, q, model, goal_set)
                if noise_rep is not None:  # the statistics use one noise rep; `mbq stats variance` takes all
                    q = q.where(RunRow.noise_rep == noise_rep)
                runs = [r for r in s.exec(q) if (not budgets or r[2].name in budgets) and vmatch(r[1].id)]
                eps: dict[int, list[EpisodeRow]] = {}
                for e in s.exec(select(EpisodeRow)):
                    eps.setdefault(e.run_id, []).append(e)
                sig: dict[int, dict[str, list[float]]] = {}
                for sr, run_id in s.exec(
                    select(EpisodeSignalRow, EpisodeRow.run_id).join(EpisodeRow, EpisodeRow.id == EpisodeSignalRow.episode_id)
                ):
                    sig.setdefault(run_id, {}).setdefault(sr.name, []).append(sr.value)
                run_sig: dict[int, dict[str, float]] = {}
                for rs in s.exec(select(RunSignalRow)):
                    run_sig.setdefault(rs.run_id, {})[rs.name] = rs.value
                for run, var, bud, size in runs:
                    es = eps.get(run.id, [])
                    if not es:
                        continue
                    fds = [e.final_dist for e in es if e.final_dist is not None]
                    signals = mean_signals(sig.get(run.id, {}))
                    signals.update(run_sig.get(run.id, {}))
                    out.append(
                        RunRecord(
                            variant=var.name,
                            variant_hash=var.content_hash,
                            budget=bud.name,
                            seed=run.seed,
                            n_episodes=len(es),
                            success_rate=sum(bool(e.success) for e in es) / len(es),
                            mean_final_dist=sum(fds) / len(fds) if fds else None,
                            signals=signals,
                            size_mib=size.size_mib if size is not None else None,
                            source="mbq",
                        )
                    )
            if source != "mbq":
                for run, src, var in external_rows(s, ExternalRunRow, source, budgets, vmatch):
                    out.append(
                        RunRecord(
                            variant=var.name,
                            variant_hash=var.content_hash,
                            budget=run.budget,
                            seed=run.seed,
                            n_episodes=run.n_episodes,
                            success_rate=run.success_rate,
                            mean_final_dist=run.mean_final_dist,
                            signals=json.loads(run.signals_json),
                            size_mib=run.size_mib,
                            source=f"import:{src.name}",
                        )
                    )
        out.sort(key=lambda r: (r.source, r.budget, r.variant, r.seed))
        return out

    def variant_infos(self, *, model: str | None = None, source: str | None = None) -> list[VariantInfo]:
        """Every stored variant as a VariantInfo (one per content hash), sorted by name.

        Sizes: of the given model (name or weight hash), else of the imported source, else of the model
        this variant was last planned or quantized with in this registry, else of an imported source.
        """
        with self.read() as s:
            variants = list(s.exec(select(VariantRow).order_by(VariantRow.name)))
            sizes: dict[int, list[tuple[VariantSizeRow, ModelRow]]] = {}
            for sz, m in s.exec(
                select(VariantSizeRow, ModelRow).join(ModelRow, ModelRow.id == VariantSizeRow.model_id).order_by(VariantSizeRow.id)
            ):
                sizes.setdefault(sz.variant_id, []).append((sz, m))
            ext: dict[int, list[tuple[ExternalVariantRow, ExternalSourceRow]]] = {}
            for ev, src in s.exec(
                select(ExternalVariantRow, ExternalSourceRow).join(
                    ExternalSourceRow, ExternalSourceRow.id == ExternalVariantRow.source_id
                )
            ):
                ext.setdefault(ev.variant_id, []).append((ev, src))
        out = []
        for v in variants:
            size_mib = disk = None
            own = sizes.get(v.id, [])
            imported = ext.get(v.id, [])
            if model is not None:
                own = match_name(model, own, lambda o: (o[1].name,), lambda o: o[1].weight_hash)
                imported = []
            if source is not None:
                own = []
                imported = [(ev, src) for ev, src in imported if src.name == _source_name(source)]
            if own:
                size_mib, disk = own[-1][0].size_mib, own[-1][0].disk_bytes
            elif imported:
                size_mib, disk = imported[-1][0].size_mib, imported[-1][0].disk_bytes
            out.append(
                VariantInfo(
                    name=v.name,
                    content_hash=v.content_hash,
                    family=v.family,
                    encoder_bits=v.encoder_bits,
                    predictor_bits=v.predictor_bits,
                    retention_pct=v.retention_pct,
                    retention_order=v.retention_order,
                    size_mib=size_mib,
                    disk_bytes=disk,
                    aliases=v.aliases,
                )
            )
        return out

    def provenance(self, source: str | None = None) -> dict[str, Any]:
        """What produced the stored results: models, code versions, budgets, goal sets, sources, counts, dates.

        source: the provenance of one source's results only: "mbq" (no imported sources listed), or
        "import:<name>" (that import only; the registry's own models, budgets and goal sets left out,
        as they say nothing about it). None: everything.
        """
        with self.read() as s:
            models = [
                {"name": m.name, "weight_hash": m.weight_hash, "path": m.path}
                for m in s.exec(select(ModelRow).order_by(ModelRow.id))
            ]
            budget_rows = list(s.exec(select(BudgetRow).order_by(BudgetRow.name)))
            budgets = {b.name: json.loads(b.fields_json) for b in budget_rows}
            renamed = {b.name: b.renamed_from for b in budget_rows if b.renamed_from}
            goal_sets = []
            for gs in s.exec(select(GoalSetRow).order_by(GoalSetRow.name)):
                seeds = sorted(set(s.exec(select(GoalRow.seed).where(GoalRow.goal_set_id == gs.id))))
                n = s.exec(select(sa.func.count(GoalRow.id)).where(GoalRow.goal_set_id == gs.id)).one()
                goal_sets.append(
                    {"name": gs.name, "env": gs.env, "layout": json.loads(gs.layout_json), "seeds": seeds, "n_goals": n, "sampler": gs.sampler}
                )
            code_versions = sorted({v for v in s.exec(select(RunRow.code_version)) if v})
            from mbq.registry.records import run_machines

            machines: list[dict[str, Any]] = []
            for mj in s.exec(select(RunRow.machine_json).where(RunRow.machine_json.is_not(None))):
                machines += [m for m in run_machines(mj) if m not in machines]
            n_runs = s.exec(select(sa.func.count(RunRow.id))).one()
            n_done = s.exec(select(sa.func.count(RunRow.id)).where(RunRow.state == "done")).one()
            n_eps = s.exec(select(sa.func.count(EpisodeRow.id))).one()
            first, last = s.exec(select(sa.func.min(EpisodeRow.created_at), sa.func.max(EpisodeRow.created_at))).one()
            srcs = [
                {
                    "name": src.name,
                    "file_hash": src.file_hash,
                    "path": src.path,
                    "imported_at": src.imported_at,
                    "n_episodes": s.exec(
                        select(sa.func.count(ExternalEpisodeRow.id)).where(ExternalEpisodeRow.source_id == src.id)
                    ).one(),
                }
                for src in s.exec(select(ExternalSourceRow).order_by(ExternalSourceRow.name))
            ]
        out = {
            "registry": str(self.path),
            "schema_version": SCHEMA_VERSION,
            "mbq_version": __version__,
            "models": models,
            "code_versions": code_versions,
            "machines": machines,  # distinct machine records of the runs (migration run_machine)
            "budgets": budgets,
            "budget_renames": renamed,  # name -> name before migration budget_rules
            "goal_sets": goal_sets,
            "runs": n_runs,
            "runs_done": n_done,
            "episodes": n_eps,
            "first_episode_at": first,
            "last_episode_at": last,
            "external_sources": srcs,
            "generated_at": utcnow(),
        }
        if source == "mbq":
            out["external_sources"] = []
        elif source is not None:
            out.update(models=[], code_versions=[], goal_sets=[], budgets={},
                       external_sources=[x for x in srcs if x["name"] == _source_name(source)])
        return out

    # -- helpers ---------------------------------------------------------------------------------


def _episode_record(
    ep: Any, var: VariantRow, budget: str, seed: int, signals: dict[str, float], source: str, rules: str | None = None
) -> EpisodeRecord:
    """An EpisodeRecord from a stored episode row (mbq's own or an imported one) and its variant."""
    return EpisodeRecord(
        variant=var.name, variant_hash=var.content_hash, budget=budget, seed=seed, episode=ep.episode,
        success=bool(ep.success), init_dist=ep.init_dist, final_dist=ep.final_dist, signals=signals, source=source,
        rules=rules,
    )


