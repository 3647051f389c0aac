"""A study's declared comparisons as a design: pairs needed, power of what is planned, sequential looks.

Pure: a StudySpec (and, for the pairs a study plans, its resolved cells) in, frozen records out. The
pairs needed come from the exact sign-test power of mbq.stats.power at the declared smallest difference
and discordance prior; the sequential looks from the declaration (or four equal looks up to the cap),
in pairs, each a whole number of episodes per seed of the comparison.

A pair of a comparison A vs B at a budget is one (seed, episode) both planned there. With seeds
s_1..s_m shared by A and B at that budget, a look of n pairs is n / m episodes of every seed.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Any, Sequence

from mbq.errors import ConfigError, InputError
from mbq.study.spec import Comparison, StudySpec

DEFAULT_LOOKS = 4


def study_hash(text: str) -> str:
    """sha256 of a study file's text (what the registry records before the study's first episode)."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class ComparisonPlan:
    """One declared comparison at one budget, with what its design asks for."""

    comparison: Comparison
    budget: str
    seeds: tuple[int, ...]  # shared by A and B at the budget
    pairs_planned: int  # by the study's fixed cells
    pairs_needed: int | None  # fixed sign test at delta, discordance, alpha, power (None: no design)
    power_needed: float | None  # exact power at pairs_needed
    power_planned: float | None  # exact power of pairs_planned at the declared difference
    cap: int | None  # max_pairs, else the last look, else pairs_needed
    looks: tuple[int, ...]  # pairs at each look (sequential), () when none can be made
    note: str = ""
    hashes: tuple[str, str] = ("", "")  # content hashes of A and B

    @property
    def label(self) -> str:
        return f"{self.comparison.a} vs {self.comparison.b} @ {self.budget}"

    def episodes_at(self, look: int) -> int:
        """Episodes per seed (of A and of B) that look `look` (1-based) needs."""
        return self.looks[look - 1] // len(self.seeds)


def _default_looks(cap: int, m: int) -> tuple[int, ...]:
    step = max(1, math.ceil(cap / (DEFAULT_LOOKS * m))) * m
    n = max(1, math.ceil(cap / step))
    return tuple(step * (i + 1) for i in range(n))


def plan_comparisons(spec: StudySpec, cells: Sequence[Any], hashes: dict[str, str]) -> list[ComparisonPlan]:
    """A ComparisonPlan per declared comparison and budget.

    cells: the resolved study's cells (variant_hash, budget, seed, episodes); hashes: declared variant
    name -> content hash. A comparison without a budget is planned at every budget where both are.
    """
    from mbq.stats.power import required_units, sign_test_power  # noqa: PLC0415

    eps: dict[tuple[str, str], dict[int, int]] = {}
    for c in cells:
        eps.setdefault((c.variant_hash, c.budget), {})[c.seed] = c.episodes
    out = []
    for comp in spec.comparisons:
        for name in (comp.a, comp.b):
            if name not in hashes:
                raise ConfigError(f"comparison {comp.label}: {name!r} is not a variant of the study's stages; "
                                  f"valid: {', '.join(hashes)}")
        ha, hb = hashes[comp.a], hashes[comp.b]
        budgets = [comp.budget] if comp.budget else [b for b in spec.budget_names if (ha, b) in eps and (hb, b) in eps]
        for bud in budgets:
            ea, eb = eps.get((ha, bud), {}), eps.get((hb, bud), {})
            seeds = tuple(sorted(set(ea) & set(eb)))
            planned = sum(min(ea[s], eb[s]) for s in seeds)
            needed = power_needed = power_planned = None
            note = ""
            if comp.designed:
                try:
                    pr = required_units(comp.delta, comp.discordance, alpha=comp.alpha, power=comp.power)
                    needed, power_needed = pr.n_units, pr.achieved_power
                except InputError as e:  # a power out of reach is reported beside the comparison, not fatal
                    note = str(e)
                power_planned = sign_test_power(planned, comp.delta, comp.discordance, comp.alpha) if planned else 0.0
            cap = comp.max_pairs or (comp.looks[-1] if comp.looks else needed)
            looks: tuple[int, ...] = ()
            if seeds and comp.looks:
                looks = comp.looks
                bad = [n for n in looks if n % len(seeds)]
                if bad:
                    raise ConfigError(f"comparison {comp.label} at {bud}: looks {bad} are not a whole number of "
                                      f"episodes for its {len(seeds)} seeds ({_seeds(seeds)}); use multiples of "
                                      f"{len(seeds)}")
            elif seeds and cap:
                looks = _default_looks(cap, len(seeds))
            if looks and comp.max_pairs is None and comp.looks == ():
                cap = looks[-1]
            if not seeds:
                note = note or f"A and B share no seed at {bud}: nothing to compare"
            out.append(ComparisonPlan(comp, bud, seeds, planned, needed, power_needed, power_planned, cap, looks, note,
                                      (ha, hb)))
    return out


def _seeds(seeds: Sequence[int]) -> str:
    return ", ".join(map(str, seeds))


__all__ = ["ComparisonPlan", "DEFAULT_LOOKS", "plan_comparisons", "study_hash"]
