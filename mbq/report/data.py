"""Everything a report shows, computed once from plain records by mbq.stats.

`ReportData` takes the records the registry returned (or synthetic ones) and exposes the stats
results each table and figure needs. A piece whose data is missing raises `Missing` with a note that
names the command which would produce the data; the builder turns it into a skipped section.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Sequence

from mbq import stats
from mbq.errors import MbqError
from mbq.records import EpisodeRecord, RunRecord, VariantInfo
from mbq.report.frontier import FrontierPoint, pareto_flags

DEFAULT_SIZE_TOLERANCE = 0.15

PLAN_HINT = "`mbq plan --variant fp32 --variant uniform_int4 --variant mixed_int4 --budget bA`"
IMPORT_HINT = "`mbq import outcomes FILE.csv`"


class Missing(Exception):
    """A report piece cannot be built from the data at hand; `note` says what would produce it."""

    def __init__(self, note: str):
        super().__init__(note)
        self.note = note


@dataclass(frozen=True)
class ReportInputs:
    """The records and settings a report is built from.

    comparisons: (A, B) variant names declared by a study (used for the matchups table and appended
    to the paired effects); empty means the study's defaults.
    budgets: restrict every piece to these budgets (None = all present).
    """

    episodes: Sequence[EpisodeRecord]
    runs: Sequence[RunRecord] = ()
    variants: Sequence[VariantInfo] = ()
    provenance: dict[str, Any] = field(default_factory=dict)
    comparisons: Sequence[tuple[str, str]] = ()
    budgets: Sequence[str] | None = None
    seed: int = stats.DEFAULT_SEED
    n_resamples: int = stats.DEFAULT_RESAMPLES
    level: float = stats.DEFAULT_LEVEL
    size_tolerance: float = DEFAULT_SIZE_TOLERANCE
    title: str = "mbq study report"
    source: str | None = None  # which registry source the records came from, for the provenance
    rep_episodes: Sequence[EpisodeRecord] = ()  # every planner-noise rep (only when some rep > 0), for the noise split
    baseline: str = stats.BASELINE  # every variant is compared paired against this one first
    goal_set: str | None = None  # the goal set and model a hint's `mbq plan` names (None: the only one stored)
    model_name: str | None = None


class ReportData:
    """Lazily computed stats results for one report (each property is computed at most once)."""

    def __init__(self, inputs: ReportInputs):
        self.inputs = inputs
        want = None if inputs.budgets is None else set(inputs.budgets)
        self.episodes = [r for r in inputs.episodes if want is None or r.budget in want]
        self._runs_in = [r for r in inputs.runs if want is None or r.budget in want]

    # -- basics -------------------------------------------------------------------------------------

    @cached_property
    def index(self) -> stats.VariantIndex:
        return stats.VariantIndex.build(self.inputs.variants, self.episodes)

    @cached_property
    def families(self) -> dict[str, str]:
        """variant hash -> family."""
        return {v.content_hash: v.family for v in self.index.variants}

    @cached_property
    def runs(self) -> list[RunRecord]:
        """Run-level records: the stored ones first, then cells only the episodes have.

        mbq.stats's duplicate rule (first wins) then keeps a stored run over the one aggregated from
        its episodes, so imported summaries are used as given.
        """
        return list(self._runs_in) + stats.runs_from_episodes(self.episodes)

    def require_results(self) -> None:
        if not self.episodes and not self._runs_in:
            raise Missing(f"no results in the registry: run {self.plan_hint()} or {IMPORT_HINT}")

    # -- frontier points --------------------------------------------------------------------------

    @cached_property
    def points(self) -> list[FrontierPoint]:
        """One point per (variant, budget): run-level success and CI (mbq.stats), sizes, Pareto flag."""
        self.require_results()
        summary = stats.run_level_summary(self.runs, level=self.inputs.level)
        infos = {v.content_hash: v for v in self.index.variants}
        raw = []
        for s in summary:
            v = infos.get(s.variant_hash) or VariantInfo(s.variant, s.variant_hash, "custom")
            size = v.size_mib if v.size_mib is not None else s.size_mib
            raw.append((s, v, size))
        out = []
        for budget in sorted({s.budget for s, _, _ in raw}):
            here = [(s, v, size) for s, v, size in raw if s.budget == budget]
            flags = pareto_flags([size for _, _, size in here], [s.mean for s, _, _ in here])
            for (s, v, size), flag in zip(here, flags):
                out.append(FrontierPoint(
                    variant=v.name, variant_hash=v.content_hash, family=v.family, budget=budget, size_mib=size,
                    disk_bytes=v.disk_bytes, success=s.mean, ci_low=s.ci_low, ci_high=s.ci_high, n_seeds=s.n_seeds,
                    pareto=flag, n_episodes=s.n_episodes, n_successes=s.n_successes, ep_low=s.ep_low,
                    ep_high=s.ep_high, seeds_agree=s.seeds_agree, level=s.level, encoder_bits=v.encoder_bits,
                    predictor_bits=v.predictor_bits, retention_pct=v.retention_pct, retention_order=v.retention_order,
                ))
        return out

    @property
    def interval(self) -> str:
        """Which success interval the figures draw: "episodes" (Wilson) for mbq's own runs, whose seeds
        only draw start-goal pairs, "seeds" (t over seed means) for imported results, whose seeds may be
        training or planner seeds that differ systematically."""
        return "episodes" if self.inputs.source in (None, "mbq") else "seeds"

    def sized_points(self) -> list[FrontierPoint]:
        pts = [p for p in self.points if p.size_mib is not None]
        if not pts:
            raise Missing("no variant has a recorded size: sizes are recorded when `mbq plan` or "
                          "`mbq quantize VARIANT` runs on a model (imports carry them with --summary)")
        return pts

    # -- paired statistics ----------------------------------------------------------------------

    def _need_episodes(self) -> None:
        self.require_results()
        if not self.episodes:
            raise Missing(f"no per-episode outcomes (only run-level ones): run {self.plan_hint()} "
                          f"or import per-episode outcomes with {IMPORT_HINT}")

    @cached_property
    def baseline_rows(self) -> list[Any]:
        """Every variant against the baseline (fp32 unless declared), per budget, Holm over these rows.

        StudyRows ordered by budget, then as the outcome tables order variants; empty when the baseline
        has no episodes."""
        self._need_episodes()
        from mbq.report.figures import budget_sort_key, variant_sort_key

        table = stats.baseline_table(self.episodes, self.index, baseline=self.inputs.baseline, seed=self.inputs.seed,
                                     n_resamples=self.inputs.n_resamples, level=self.inputs.level)
        pts = {(p.variant_hash, p.budget): p for p in self.points}

        def key(row):
            r = row.result
            p = pts.get((r.hash_a, r.budget))
            return (budget_sort_key(r.budget), variant_sort_key(p) if p is not None else (99,), r.variant_a)

        return sorted(table.rows, key=key)

    def baseline(self) -> list[Any]:
        """`baseline_rows`, or Missing naming the command that plans the baseline beside the others."""
        rows = self.baseline_rows
        if not rows:
            base = self.inputs.baseline
            have = self.index.get(base) is not None and any(
                r.variant_hash == self.index.get(base).content_hash for r in self.episodes)
            why = (f"{base} has no episode at a budget where another variant has" if have
                   else f"{base} has no per-episode results")
            raise Missing(f"no variant is paired with the baseline: {why}; plan it on the same goals, e.g. "
                          f"{self.plan_hint([base])}")
        return rows

    def plan_hint(self, variants: Sequence[str] | None = None, budget: str | None = None, extra: str = "") -> str:
        """A `mbq plan` line for this registry: its own world's goal set, model and budget.

        A hint names the goal set and model of the records at hand, so running it adds to this study
        (a bare `--budget bA` would make a Wall goal set in a PushT registry)."""
        prov = self.inputs.provenance or {}
        names = list(variants) if variants else ["fp32", "uniform_int4", "mixed_int4"]
        budgets = sorted({r.budget for r in self.episodes} | {r.budget for r in self._runs_in})
        bud = budget or (budgets[0] if budgets else "bA")
        parts = ["mbq plan"] + [f"--variant {v}" for v in names] + [f"--budget {bud}"] + ([extra] if extra else [])
        goal_sets = [g.get("name") for g in prov.get("goal_sets") or [] if g.get("name")]
        if self.inputs.goal_set is not None:
            goal_sets = [self.inputs.goal_set]
        if len(goal_sets) == 1:
            parts.append(f"--goals {goal_sets[0]}")
        models = [m.get("name") for m in prov.get("models") or [] if m.get("name")]
        if self.inputs.model_name is not None:
            models = [self.inputs.model_name]
        if len(models) == 1:
            parts.append(f"--model {models[0]}")
        return "`" + " ".join(parts) + "`"

    def paired_entries(self) -> list[tuple[Any, float | None]]:
        """(PairedResult, Holm p) of the comparisons after the baseline ones: the study's defaults (Holm
        over them), then its declared comparisons (Holm over those); a pair already in the baseline
        table is not repeated."""
        base = {(r.result.hash_a, r.result.hash_b, r.result.budget) for r in self.baseline_rows}
        st = self.study_or_none()
        rows = [(r.result, r.p_holm) for r in st.rows] if st is not None else []
        extra = [r for r in self.declared_results()
                 if (r.hash_a, r.hash_b, r.budget) not in base and (r.hash_b, r.hash_a, r.budget) not in base]
        from mbq.stats.multiple import holm

        return rows + list(zip(extra, holm([r.stats.p_sign for r in extra]) if extra else []))

    def study_or_none(self) -> stats.StudyTable | None:
        """`study`, or None when it has nothing to show."""
        try:
            return self.study
        except Missing:
            return None

    @cached_property
    def study(self) -> stats.StudyTable:
        """The study's default comparisons with Holm-adjusted p values (as `mbq stats all`)."""
        self._need_episodes()
        table = stats.study_table(self.episodes, self.index, seed=self.inputs.seed,
                                  n_resamples=self.inputs.n_resamples, level=self.inputs.level)
        if not table.rows and not self.declared_results():
            raise Missing("no default comparison has data (mixed_intB with uniform_intB at one budget, or an "
                          "asymmetric eEpP with uniform_int4/mixed_int4): run e.g. "
                          f"{self.plan_hint(['mixed_int4', 'uniform_int4'])}")
        return table

    def _declared_pairs(self) -> list[tuple[VariantInfo, VariantInfo]]:
        """Declared comparisons whose two variants both have results (others wait for their runs)."""
        out = []
        for a, b in self.inputs.comparisons:
            va, vb = self.index.get(a), self.index.get(b)
            if va is not None and vb is not None and va.content_hash != vb.content_hash:
                out.append((va, vb))
        if self.inputs.comparisons and not out:
            names = ", ".join(f"{a} vs {b}" for a, b in self.inputs.comparisons)
            raise Missing(f"no declared comparison ({names}) has results for both variants: plan them, e.g. "
                          f"{self.plan_hint(list(self.inputs.comparisons[0]))}")
        return out

    def declared_results(self) -> list[Any]:
        """`declared`, or [] when no declared comparison has data yet."""
        try:
            return self.declared
        except Missing:
            return []

    @cached_property
    def declared(self) -> list[Any]:
        """PairedResults of the declared comparisons not already among the defaults, per budget."""
        if not self.inputs.comparisons:
            return []
        self._need_episodes()
        defaults = {(k, a.content_hash, b.content_hash, bud)
                    for k, a, b, bud in stats.default_comparisons(self.episodes, self.index)}
        have = {(a, b, bud) for _, a, b, bud in defaults}
        out = []
        for va, vb in self._declared_pairs():
            comp = stats.compare_paired(self.episodes, va, vb, pooled=False, seed=self.inputs.seed,
                                        n_resamples=self.inputs.n_resamples, level=self.inputs.level)
            out += [r for r in comp.per_budget if (va.content_hash, vb.content_hash, r.budget) not in have]
        return out

    @cached_property
    def matchup_tables(self) -> list[Any]:
        """Matchups of the declared comparisons, else of the strict replication's pairs present."""
        self._need_episodes()
        pairs = self._declared_pairs() if self.inputs.comparisons else self._strict_pairs()
        out = []
        for va, vb in pairs:
            t = stats.matchups(self.episodes, va, vb)
            if any(r.n_units for r in t.rows):
                out.append(t)
        if not out:
            raise Missing("no strict-replication pair has shared episodes (mixed_intB vs uniform_intB, "
                          "tail- vs head-first retention): run e.g. "
                          f"{self.plan_hint(['ret50_tail', 'ret50_head'])}")
        return out

    def _strict_pairs(self) -> list[tuple[VariantInfo, VariantInfo]]:
        have = {r.variant_hash for r in self.episodes}
        pairs = []
        for bits in (8, 6, 4, 3, 2):
            m, u = self.index.get(f"mixed_int{bits}"), self.index.get(f"uniform_int{bits}")
            if m and u and m.content_hash in have and u.content_hash in have and m.content_hash != u.content_hash:
                pairs.append((m, u))
        ret = [v for v in self.index.variants if v.family == "retention" and v.content_hash in have]
        for t in sorted((v for v in ret if v.retention_order == "tail"), key=lambda v: v.retention_pct or 0):
            for h in ret:
                if h.retention_order == "head" and h.retention_pct == t.retention_pct:
                    pairs.append((t, h))
        return pairs

    @cached_property
    def bins(self) -> list[Any]:
        """Difficulty bins per budget over the variants present there (protocol default bin counts)."""
        self._need_episodes()
        from mbq.report.figures import budget_sort_key, variant_sort_key

        out = []
        pts = {(p.variant_hash, p.budget): p for p in self.points}
        for budget in sorted({r.budget for r in self.episodes}, key=budget_sort_key):
            hashes = {r.variant_hash for r in self.episodes if r.budget == budget}
            infos = [v for v in self.index.variants if v.content_hash in hashes]
            infos.sort(key=lambda v: variant_sort_key(pts[(v.content_hash, budget)]) if (v.content_hash, budget) in pts else (99,))
            out.append(stats.difficulty_bins(self.episodes, infos, budget, level=self.inputs.level))
        return out

    @cached_property
    def mech(self) -> stats.MechResult:
        """Spearman rho between run-level success and each divergence signal."""
        self.require_results()
        try:
            res = stats.mechanistic(self.runs, self.episodes, seed=self.inputs.seed,
                                    n_resamples=self.inputs.n_resamples, level=self.inputs.level)
        except MbqError as e:
            raise Missing(str(e)) from e
        if not any(r.rho is not None for r in res.rows if not r.definitional):
            if not any(r.n_points >= 2 for r in res.rows):
                raise Missing("no run-level divergence signals: `mbq plan` records them per episode; "
                              "for imported results add `--mech FILE` to `mbq import outcomes`")
            raise Missing(f"Spearman rho is undefined: run-level success or every divergence signal is constant "
                          f"over the {res.n_points} runs; plan variants that differ, e.g. "
                          f"{self.plan_hint(['uniform_int3', 'fp32'])}")
        return res

    @cached_property
    def near_size_pairs(self) -> list[tuple[FrontierPoint, FrontierPoint, Any]]:
        """Pairs of variants from different families within the size tolerance, with their paired delta."""
        tol = self.inputs.size_tolerance
        from mbq.report.figures import budget_sort_key

        pts = self.sized_points()
        infos = {v.content_hash: v for v in self.index.variants}
        seen, out = set(), []
        for budget in sorted({p.budget for p in pts}, key=budget_sort_key):
            here = sorted((p for p in pts if p.budget == budget), key=lambda p: p.size_mib)
            for a in here:
                cands = [b for b in here if b.family != a.family and b.variant_hash != a.variant_hash
                         and abs(b.size_mib - a.size_mib) <= tol * max(a.size_mib, b.size_mib)]
                if not cands:
                    continue
                b = min(cands, key=lambda b: abs(b.size_mib - a.size_mib))
                lo, hi = sorted((a, b), key=lambda p: (p.size_mib, p.variant))
                key = (budget, lo.variant_hash, hi.variant_hash)
                if key in seen:
                    continue
                seen.add(key)
                res = None
                if self.episodes:
                    r = stats.paired_result(self.episodes, infos[lo.variant_hash], infos[hi.variant_hash], budget,
                                            seed=self.inputs.seed, n_resamples=self.inputs.n_resamples,
                                            level=self.inputs.level)
                    res = r if r.stats.n_units else None
                out.append((lo, hi, res))
        if not out:
            raise Missing(f"no two variants of different families lie within {tol:.0%} of each other's size"
                          f"{self._nearest_pair_note(pts)}; plan a variant of another family whose size "
                          "(`mbq quantize VARIANT` prints it) lies within that tolerance of one already planned")
        out.sort(key=lambda t: (budget_sort_key(t[0].budget), t[0].size_mib))
        return out

    @staticmethod
    def _nearest_pair_note(pts: Sequence[FrontierPoint]) -> str:
        """The closest pair of different families, so the reader sees how far off the nearest one is."""
        best = None
        for a in pts:
            for b in pts:
                if a.family != b.family and a.size_mib <= b.size_mib and a.variant_hash != b.variant_hash:
                    gap = b.size_mib / a.size_mib - 1 if a.size_mib > 0 else float("inf")
                    if best is None or gap < best[0]:
                        best = (gap, a, b)
        if best is None:
            return ""
        gap, a, b = best
        return (f" (the nearest pair, {a.variant} at {a.size_mib:.3g} MiB and {b.variant} at {b.size_mib:.3g} MiB, "
                f"is {gap:.0%} apart)")

    # -- noise and power ---------------------------------------------------------------------------

    @cached_property
    def noise_splits(self) -> list[Any]:
        """Goal-sampling vs planner-noise variance per (variant, budget) planned with noise reps."""
        self.require_results()
        want = None if self.inputs.budgets is None else set(self.inputs.budgets)
        eps = [r for r in self.inputs.rep_episodes if want is None or r.budget in want]
        if not stats.has_noise_reps(eps):
            raise Missing("no goal was planned with more than one planner noise seed: run e.g. "
                          f"{self.plan_hint(['fp32'], extra='--noise-reps 3')}")
        from mbq.report.figures import budget_sort_key

        cells = sorted({(r.variant_hash, r.budget) for r in eps if r.noise_rep},
                       key=lambda c: (budget_sort_key(c[1]), c[0]))
        out = []
        for h, b in cells:
            try:
                out.append(stats.variance_split(eps, h, b, seed=self.inputs.seed, n_resamples=self.inputs.n_resamples,
                                                level=self.inputs.level))
            except MbqError:
                continue  # reps of a single goal: nothing to split
        if not out:
            raise Missing("no variant has two goals planned with two or more noise reps: run e.g. "
                          f"{self.plan_hint(['fp32'], extra='--noise-reps 3')}")
        from mbq.report.figures import variant_sort_key

        pts = {(p.variant_hash, p.budget): p for p in self.points}
        return sorted(out, key=lambda r: (budget_sort_key(r.budget),
                                          variant_sort_key(pts[(r.variant_hash, r.budget)])
                                          if (r.variant_hash, r.budget) in pts else (99,)))

    @cached_property
    def episodes_needed(self) -> list[tuple[str, int, int, float]]:
        """(budget, discordant pairs, pairs, discordance rate) over the shared units of every comparison the
        report shows: each variant against the baseline, the defaults and the declared ones."""
        rows = [r.result for r in self.baseline_rows] + [r for r, _ in self.paired_entries()]
        out: dict[str, list[int]] = {}
        for r in rows:
            c = out.setdefault(r.budget, [0, 0])
            c[0] += r.stats.a_only + r.stats.b_only
            c[1] += r.stats.n_units
        res = [(b, k, n, k / n) for b, (k, n) in out.items() if n > 0 and k > 0]
        if not res:
            raise Missing("no paired comparison has a discordant pair yet, so the discordance rate that sets "
                          "the episodes a difference needs is unknown (every pair of variants agreed on every "
                          f"shared goal); plan more episodes, e.g. {self.plan_hint()} with more seeds")
        from mbq.report.figures import budget_sort_key

        return sorted(res, key=lambda t: budget_sort_key(t[0]))

    # -- selections for figures --------------------------------------------------------------------

    def focus_hashes(self) -> list[str]:
        """Up to five variants for bar charts: full precision, the 4-bit uniform/mixed pair, one asymmetric."""
        chosen: list[str] = []
        vs = list(self.index.variants)
        have = {r.variant_hash for r in self.episodes}
        rules = [
            lambda v: v.family == "full",
            lambda v: v.family == "uniform" and v.predictor_bits == 4,
            lambda v: v.family == "mixed" and v.predictor_bits == 4,
            lambda v: v.family == "asymmetric" and v.encoder_bits == 8,
            lambda v: v.family == "retention" and v.retention_pct == 50 and v.retention_order == "tail",
        ]
        for rule in rules:
            for v in vs:
                if rule(v) and v.content_hash in have and v.content_hash not in chosen:
                    chosen.append(v.content_hash)
                    break
        if len(chosen) < 2:  # a registry without the usual names: take the first variants shown
            for v in vs:
                if v.content_hash in have and v.content_hash not in chosen:
                    chosen.append(v.content_hash)
                if len(chosen) >= 4:
                    break
        return chosen[:5]
