"""What a paired unit is, and how duplicates are treated. The one place that decides both.

A paired unit is an (seed, episode) pair within one budget: the same start and goal planned by each
variant. Pooled over budgets, the unit is (budget, seed, episode).

Variants are identified by content hash, never by name: two names of one configuration
(``ret0_tail`` and ``uniform_int4``) are one variant, so its results are counted once.

Duplicate rule (only imported data can contain duplicates; the registry's unique keys make them
impossible for mbq's own runs): when the same (variant hash, budget, seed, episode) occurs more than
once, the FIRST occurrence in input order is kept and the others are dropped and counted.
The same rule, keyed on (variant hash, budget, seed), applies to run-level records.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np

from mbq.errors import InputError, UnknownNameError
from mbq.records import EpisodeRecord, RunRecord, VariantInfo, match_name
from mbq.stats._result import Result

T = TypeVar("T")

DUPLICATE_RULE = "keep the first occurrence in input order; later ones are dropped and counted"

UnitKey = tuple[str, int, int]  # (budget, seed, episode)


def episode_key(r: EpisodeRecord) -> tuple[str, str, int, int, int]:
    """Identity of an episode result: (variant hash, budget, seed, episode, planner-noise rep)."""
    return (r.variant_hash, r.budget, int(r.seed), int(r.episode), int(r.noise_rep))


def run_key(r: RunRecord) -> tuple[str, str, int]:
    """Identity of a run-level result: (variant hash, budget, seed)."""
    return (r.variant_hash, r.budget, int(r.seed))


@dataclass(frozen=True)
class Dropped:
    """One dropped duplicate: its index in the input and the index of the occurrence kept."""

    index: int
    kept_index: int
    key: tuple


def first_occurrence(items: Sequence[T], key: Callable[[T], Hashable]) -> tuple[list[T], list[Dropped]]:
    """Apply the duplicate rule: keep the first item per key, in input order.

    Returns (kept items in input order, dropped duplicates with the index of the item kept instead).
    """
    seen: dict[Hashable, int] = {}
    kept: list[T] = []
    dropped: list[Dropped] = []
    for i, item in enumerate(items):
        k = key(item)
        if k in seen:
            dropped.append(Dropped(i, seen[k], tuple(k) if isinstance(k, tuple) else (k,)))
        else:
            seen[k] = i
            kept.append(item)
    return kept, dropped


@dataclass(frozen=True)
class Dedup(Result):
    """Outcome of the duplicate rule on a list of records."""

    n_in: int
    n_kept: int
    n_dropped: int
    n_conflicting: int  # dropped duplicates whose outcome differs from the one kept
    rule: str = DUPLICATE_RULE


def dedupe_episodes(records: Sequence[EpisodeRecord]) -> tuple[list[EpisodeRecord], Dedup]:
    """Drop duplicate episode results (same variant hash, budget, seed, episode): first one wins."""
    kept, dropped = first_occurrence(records, episode_key)
    conflicts = sum(1 for d in dropped if bool(records[d.index].success) != bool(records[d.kept_index].success))
    return kept, Dedup(len(records), len(kept), len(dropped), conflicts)


def dedupe_runs(records: Sequence[RunRecord]) -> tuple[list[RunRecord], Dedup]:
    """Drop duplicate run-level results (same variant hash, budget, seed): first one wins."""
    kept, dropped = first_occurrence(records, run_key)
    conflicts = sum(
        1 for d in dropped if abs(records[d.index].success_rate - records[d.kept_index].success_rate) > 1e-9
    )
    return kept, Dedup(len(records), len(kept), len(dropped), conflicts)


def single_source(records: Iterable[EpisodeRecord | RunRecord]) -> str | None:
    """The one source of the records (None if there are none); InputError if they mix sources.

    Units of different sources are different episodes (other goals, other pipeline), so they are never
    paired, pooled or deduplicated against each other: callers pick one source first.
    """
    found = sorted({r.source for r in records})
    if len(found) > 1:
        raise InputError(
            f"the results come from {len(found)} sources ({', '.join(found)}); statistics use one at a time "
            "(choose one with --source)"
        )
    return found[0] if found else None


# --------------------------------------------------------------------------------------------------
# Variant names -> identities


@dataclass(frozen=True)
class VariantIndex:
    """Look up variants by display name, alias or content hash (a unique prefix of at least `MIN_HASH_PREFIX` = 6 hex digits)."""

    variants: tuple[VariantInfo, ...]
    by_name: dict[str, VariantInfo] = field(default_factory=dict)

    @classmethod
    def build(cls, variants: Iterable[VariantInfo], episodes: Iterable[EpisodeRecord] = ()) -> "VariantIndex":
        """Index VariantInfos; records whose hash has no VariantInfo get a minimal one (family "custom")."""
        infos: dict[str, VariantInfo] = {}
        for v in variants:
            infos.setdefault(v.content_hash, v)
        for r in episodes:
            if r.variant_hash not in infos:
                infos[r.variant_hash] = VariantInfo(name=r.variant, content_hash=r.variant_hash, family="custom")
        by_name: dict[str, VariantInfo] = {}
        for v in infos.values():
            for n in (v.name, *v.aliases):
                by_name.setdefault(n, v)
        return cls(tuple(infos.values()), by_name)

    def names(self) -> list[str]:
        """Every name and alias, sorted."""
        return sorted(self.by_name)

    def get(self, name: str) -> VariantInfo | None:
        """The variant for a name, alias or hash (prefix), or None."""
        if name in self.by_name:
            return self.by_name[name]
        hits = match_name(name, self.variants, lambda v: (), lambda v: v.content_hash)  # the registry's rule
        return hits[0] if len(hits) == 1 else None

    def resolve(self, name: str) -> VariantInfo:
        """The variant for a name; UnknownNameError listing the valid names otherwise."""
        v = self.get(name)
        if v is None:
            raise UnknownNameError("variant", name, self.names(), hint="names with results in the registry")
        return v


# --------------------------------------------------------------------------------------------------
# Paired units


@dataclass(frozen=True, eq=False)
class PairedUnits:
    """Aligned outcomes of two variants on the units both have.

    keys: (budget, seed, episode) per unit, sorted; y_a, y_b: (n,) int8 in {0, 1};
    init_dist: (n,) float64 start-goal distance of each unit (from A's record).
    """

    budget: str  # a budget name, or "pooled"
    keys: tuple[UnitKey, ...]
    y_a: np.ndarray
    y_b: np.ndarray
    init_dist: np.ndarray
    n_only_a: int  # units A has but B lacks (not used in the comparison)
    n_only_b: int
    dedup: Dedup

    @property
    def n(self) -> int:
        return len(self.keys)


POOLED = "pooled"


def outcomes_by_unit(episodes: Iterable[EpisodeRecord], variant_hash: str, budget: str | None) -> dict[UnitKey, EpisodeRecord]:
    """Map unit key -> the record of one variant (already deduplicated input expected)."""
    out: dict[UnitKey, EpisodeRecord] = {}
    for r in episodes:
        if r.variant_hash == variant_hash and (budget is None or r.budget == budget):
            out.setdefault((r.budget, int(r.seed), int(r.episode)), r)
    return out


def paired_units(episodes: Sequence[EpisodeRecord], hash_a: str, hash_b: str, budget: str | None) -> PairedUnits:
    """The units (seed, episode) within `budget` that both variants have; budget None pools all budgets.

    Duplicates are dropped first (rule: DUPLICATE_RULE). Raises InputError if A and B are one configuration.
    """
    if hash_a == hash_b:
        raise InputError(
            "the two variants are one configuration (same content hash); a paired comparison needs two"
        )
    single_source(episodes)
    # duplicates are counted among the two variants' records only (within the budget asked for)
    mine = [r for r in episodes if r.variant_hash in (hash_a, hash_b) and (budget is None or r.budget == budget)]
    if budget is None and (mixed := mixed_rules(mine)):
        raise InputError(
            "budgets judged under different rules are not pooled: "
            + ", ".join(f"{b} {r or 'unrecorded'}" for b, r in sorted(mixed.items()))
        )
    kept, dedup = dedupe_episodes(mine)
    a = outcomes_by_unit(kept, hash_a, budget)
    b = outcomes_by_unit(kept, hash_b, budget)
    common = sorted(set(a) & set(b))
    y_a = np.array([int(bool(a[k].success)) for k in common], dtype=np.int8)
    y_b = np.array([int(bool(b[k].success)) for k in common], dtype=np.int8)
    d0 = np.array([float(a[k].init_dist) for k in common], dtype=np.float64)
    return PairedUnits(
        budget=POOLED if budget is None else budget,
        keys=tuple(common),
        y_a=y_a,
        y_b=y_b,
        init_dist=d0,
        n_only_a=len(set(a) - set(b)),
        n_only_b=len(set(b) - set(a)),
        dedup=dedup,
    )


def rules_by_budget(episodes: Iterable[EpisodeRecord], budgets: Iterable[str] | None = None) -> dict[str, str | None]:
    """budget -> its judging rules ("success_at/oracle_stop", None where not recorded), for `budgets` (None = all)."""
    want = None if budgets is None else set(budgets)
    out: dict[str, str | None] = {}
    for r in episodes:
        if want is None or r.budget in want:
            out.setdefault(r.budget, r.rules)
    return out


def mixed_rules(episodes: Iterable[EpisodeRecord], budgets: Iterable[str] | None = None) -> dict[str, str | None] | None:
    """The budgets' rules when they judge success under more than one rule set (so must not be pooled), else None."""
    rules = rules_by_budget(episodes, budgets)
    return rules if len(set(rules.values())) > 1 else None


def budgets_of(episodes: Iterable[EpisodeRecord], hashes: Iterable[str] | None = None) -> list[str]:
    """Budgets present (for the given variant hashes, if any), sorted."""
    hs = None if hashes is None else set(hashes)
    return sorted({r.budget for r in episodes if hs is None or r.variant_hash in hs})


def runs_from_episodes(episodes: Sequence[EpisodeRecord]) -> list[RunRecord]:
    """Aggregate episode records to run-level records, one per (variant hash, budget, seed).

    success_rate = mean success; mean_final_dist = mean of the defined final distances; signals = mean
    of each signal over the episodes that have it. Duplicates are dropped first.
    """
    single_source(episodes)
    kept, _ = dedupe_episodes(episodes)
    groups: dict[tuple[str, str, int], list[EpisodeRecord]] = {}
    for r in kept:
        groups.setdefault((r.variant_hash, r.budget, int(r.seed)), []).append(r)
    out = []
    for (h, budget, seed), rs in groups.items():
        fds = [r.final_dist for r in rs if r.final_dist is not None]
        sig_names = sorted({k for r in rs for k in r.signals})
        sigs = {}
        for s in sig_names:
            vals = [r.signals[s] for r in rs if s in r.signals]
            sigs[s] = float(np.mean(vals))
        out.append(
            RunRecord(
                variant=rs[0].variant,
                variant_hash=h,
                budget=budget,
                seed=seed,
                n_episodes=len(rs),
                success_rate=float(np.mean([bool(r.success) for r in rs])),
                mean_final_dist=float(np.mean(fds)) if fds else None,
                signals=sigs,
                source=rs[0].source,
            )
        )
    return out
