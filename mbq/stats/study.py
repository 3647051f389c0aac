"""The study's default comparisons in one table, with Holm-adjusted p values next to the raw ones.

Comparisons (A vs B, per budget where both have results):
- mixed_intB vs uniform_intB for every bit width B present;
- every asymmetric variant (family "asymmetric", e.g. e6p4) vs uniform_int4 and vs mixed_int4.
Holm's adjustment runs over all rows of the table together (one family of tests).

The baseline comparisons (`baseline_table`) are a family of their own: every variant against the
unquantized baseline (fp32 unless a study declares another), per budget, Holm over those rows.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

from mbq.records import EpisodeRecord, VariantInfo
from mbq.stats._result import Result
from mbq.stats.multiple import holm
from mbq.stats.paired import DEFAULT_LEVEL, DEFAULT_RESAMPLES, DEFAULT_SEED, PairedResult, paired_result
from mbq.stats.units import VariantIndex, budgets_of, dedupe_episodes, single_source

_ASYM_NAME = re.compile(r"^e\d+p\d+$")


@dataclass(frozen=True)
class StudyRow(Result):
    kind: str  # "mixed_vs_uniform" or "asymmetric"
    result: PairedResult
    p_holm: float


BASELINE = "fp32"


@dataclass(frozen=True)
class StudyTable(Result):
    rows: tuple[StudyRow, ...]
    adjustment: str = "holm over all rows"


def _is_asymmetric(v: VariantInfo) -> bool:
    return v.family == "asymmetric" or any(_ASYM_NAME.match(n) for n in (v.name, *v.aliases))


def default_comparisons(
    episodes: Sequence[EpisodeRecord], index: VariantIndex, budgets: Sequence[str] | None = None
) -> list[tuple[str, VariantInfo, VariantInfo, str]]:
    """The (kind, A, B, budget) comparisons the data supports, in table order."""
    single_source(episodes)
    kept, _ = dedupe_episodes(episodes)
    present: dict[str, set[str]] = {}
    for r in kept:
        present.setdefault(r.budget, set()).add(r.variant_hash)
    all_budgets = budgets_of(kept) if budgets is None else list(budgets)
    out = []
    for bud in all_budgets:
        have = present.get(bud, set())

        def at(name: str) -> VariantInfo | None:
            v = index.get(name)
            return v if v is not None and v.content_hash in have else None

        for bits in range(8, 1, -1):
            m, u = at(f"mixed_int{bits}"), at(f"uniform_int{bits}")
            if m is not None and u is not None and m.content_hash != u.content_hash:
                out.append(("mixed_vs_uniform", m, u, bud))
        refs = [v for v in (at("uniform_int4"), at("mixed_int4")) if v is not None]
        asyms = sorted(
            (v for v in index.variants if v.content_hash in have and _is_asymmetric(v)), key=lambda v: v.name
        )
        for a in asyms:
            for ref in refs:
                if ref.content_hash != a.content_hash:
                    out.append(("asymmetric", a, ref, bud))
    return out


def study_table(
    episodes: Sequence[EpisodeRecord],
    index: VariantIndex,
    *,
    budgets: Sequence[str] | None = None,
    seed: int = DEFAULT_SEED,
    n_resamples: int = DEFAULT_RESAMPLES,
    level: float = DEFAULT_LEVEL,
) -> StudyTable:
    """Run every default comparison and Holm-adjust their sign-test p values together."""
    comps = default_comparisons(episodes, index, budgets)
    results = [
        (kind, paired_result(episodes, a, b, bud, seed=seed, n_resamples=n_resamples, level=level))
        for kind, a, b, bud in comps
    ]
    adj = holm([r.stats.p_sign for _, r in results])
    return StudyTable(tuple(StudyRow(k, r, p) for (k, r), p in zip(results, adj)))


def baseline_comparisons(
    episodes: Sequence[EpisodeRecord], index: VariantIndex, baseline: str = BASELINE,
    budgets: Sequence[str] | None = None,
) -> list[tuple[str, VariantInfo, VariantInfo, str]]:
    """("vs_baseline", variant, baseline, budget) for every other variant planned at a budget with the baseline.

    Variants come in the index's order; a second name of the baseline's configuration is not compared
    with itself. Empty when the baseline is unknown or has no results.
    """
    single_source(episodes)
    kept, _ = dedupe_episodes(episodes)
    base = index.get(baseline)
    if base is None:
        return []
    present: dict[str, set[str]] = {}
    for r in kept:
        present.setdefault(r.budget, set()).add(r.variant_hash)
    out = []
    for bud in budgets_of(kept) if budgets is None else list(budgets):
        have = present.get(bud, set())
        if base.content_hash not in have:
            continue
        seen = {base.content_hash}
        for v in index.variants:
            if v.content_hash in have and v.content_hash not in seen:
                seen.add(v.content_hash)
                out.append(("vs_baseline", v, base, bud))
    return out


def baseline_table(
    episodes: Sequence[EpisodeRecord],
    index: VariantIndex,
    *,
    baseline: str = BASELINE,
    budgets: Sequence[str] | None = None,
    seed: int = DEFAULT_SEED,
    n_resamples: int = DEFAULT_RESAMPLES,
    level: float = DEFAULT_LEVEL,
) -> StudyTable:
    """Every variant against the baseline (A = variant, B = baseline), Holm over these rows together."""
    comps = baseline_comparisons(episodes, index, baseline, budgets)
    results = [paired_result(episodes, a, b, bud, seed=seed, n_resamples=n_resamples, level=level)
               for _, a, b, bud in comps]
    adj = holm([r.stats.p_sign for r in results])
    return StudyTable(tuple(StudyRow("vs_baseline", r, p) for r, p in zip(results, adj)),
                      adjustment=f"holm over the comparisons with {baseline}")
