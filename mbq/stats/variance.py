"""How much of the variance of success is goal sampling, and how much is planner noise?

Data: the same goals planned K times, each time with its own planner noise seed (`mbq plan
--noise-reps K`): y[g, k] in {0, 1} for goal g = (seed, episode) and noise rep k. One-way random-effects
analysis of variance over the G goals that have all K reps (a balanced design):

    MSW = sum_g sum_k (y[g,k] - ybar[g])^2 / (G (K - 1))        estimates  s2_noise
    MSB = K sum_g (ybar[g] - ybar)^2 / (G - 1)                  estimates  K s2_goal + s2_noise
    s2_goal = max(0, (MSB - MSW) / K)

s2_noise is the variance of one episode's outcome from the planner's noise alone (goal held fixed);
s2_goal the variance of the goal's own success probability over the goal distribution. A success rate
over n episodes, one rep each, then has variance (s2_goal + s2_noise) / n, and its planner-noise part
alone (what rerunning the same goals with other noise seeds moves) has sd sqrt(s2_noise / n).
CIs: percentile bootstrap over goals (whole goals, all their reps, resampled with replacement).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mbq.errors import InputError
from mbq.records import EpisodeRecord
from mbq.stats._result import Result
from mbq.stats.paired import DEFAULT_LEVEL, DEFAULT_RESAMPLES, DEFAULT_SEED, _check_boot_args
from mbq.stats.units import dedupe_episodes, single_source

DEFAULT_N_FOR_FLOOR = 50  # episodes at which the planner-noise floor is quoted (peers quote it at 50)


def variance_components(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(s2_goal, s2_noise) of outcome matrices y: (..., G, K), G >= 2 goals and K >= 2 reps each."""
    y = np.asarray(y, dtype=np.float64)
    g, k = y.shape[-2], y.shape[-1]
    if g < 2 or k < 2:
        raise InputError(f"the variance split needs at least 2 goals with at least 2 noise reps each (got {g} x {k})")
    gm = y.mean(axis=-1)
    msw = ((y - gm[..., None]) ** 2).sum(axis=(-2, -1)) / (g * (k - 1))
    msb = k * ((gm - gm.mean(axis=-1, keepdims=True)) ** 2).sum(axis=-1) / (g - 1)
    return np.maximum(0.0, (msb - msw) / k), msw


@dataclass(frozen=True)
class VarianceSplit(Result):
    """Goal-sampling and planner-noise variance of success for one (variant, budget)."""

    variant: str
    variant_hash: str
    budget: str
    n_goals: int  # goals with every one of the K reps
    n_reps: int  # K
    n_goals_left_out: int  # goals with fewer reps (left out: the design must be balanced)
    success: float  # mean over the goals x reps used
    var_goal: float
    var_noise: float
    share_noise: float | None  # var_noise / (var_goal + var_noise); None when both are 0
    share_noise_low: float | None  # bootstrap over goals
    share_noise_high: float | None
    noise_sd_at_n: float  # sqrt(var_noise / n_floor): the planner-noise sd of a success rate over n episodes
    total_sd_at_n: float  # sqrt((var_goal + var_noise) / n_floor)
    n_floor: int
    level: float
    n_resamples: int
    seed: int


def variance_split(
    episodes: Sequence[EpisodeRecord],
    variant_hash: str,
    budget: str,
    *,
    n_floor: int = DEFAULT_N_FOR_FLOOR,
    seed: int = DEFAULT_SEED,
    n_resamples: int = DEFAULT_RESAMPLES,
    level: float = DEFAULT_LEVEL,
) -> VarianceSplit:
    """Split the variance of one variant's success at one budget into goal sampling and planner noise.

    episodes: records of every noise rep (EpisodeRecord.noise_rep). Goals are (seed, episode); the
    largest K such that at least two goals have reps 0..K-1 is used, with those goals.
    """
    _check_boot_args(n_resamples, level)
    if n_floor < 1:
        raise InputError(f"the episode count for the noise floor must be at least 1, got {n_floor}")
    single_source(episodes)
    mine = [r for r in episodes if r.variant_hash == variant_hash and r.budget == budget]
    if not mine:
        raise InputError(f"no episodes of this variant at budget {budget!r}")
    kept, _ = dedupe_episodes(mine)
    by_goal: dict[tuple[int, int], dict[int, int]] = {}
    for r in kept:
        by_goal.setdefault((int(r.seed), int(r.episode)), {})[int(r.noise_rep)] = int(bool(r.success))
    best_k = 0
    for k in range(2, max(len(v) for v in by_goal.values()) + 1):
        if sum(all(j in v for j in range(k)) for v in by_goal.values()) >= 2:
            best_k = k
    if best_k < 2:
        raise InputError(
            f"{mine[0].variant} at {budget} has no two goals planned with two or more noise reps; "
            f"plan them with `mbq plan --variant {mine[0].variant} --budget {budget} --noise-reps 3`"
        )
    goals = sorted(g for g, v in by_goal.items() if all(j in v for j in range(best_k)))
    y = np.array([[by_goal[g][j] for j in range(best_k)] for g in goals], dtype=np.float64)
    vg, vn = (float(x) for x in variance_components(y))
    tot = vg + vn
    share = vn / tot if tot > 0 else None
    lo = hi = None
    if share is not None:
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, len(goals), size=(n_resamples, len(goals)))
        bg, bn = variance_components(y[idx])
        bt = bg + bn
        ok = bt > 0
        if ok.any():
            lo, hi = (float(v) for v in np.quantile(bn[ok] / bt[ok], [(1 - level) / 2, (1 + level) / 2]))
    return VarianceSplit(
        variant=mine[0].variant,
        variant_hash=variant_hash,
        budget=budget,
        n_goals=len(goals),
        n_reps=best_k,
        n_goals_left_out=len(by_goal) - len(goals),
        success=float(y.mean()),
        var_goal=vg,
        var_noise=vn,
        share_noise=share,
        share_noise_low=lo,
        share_noise_high=hi,
        noise_sd_at_n=float(np.sqrt(vn / n_floor)),
        total_sd_at_n=float(np.sqrt(tot / n_floor)),
        n_floor=int(n_floor),
        level=level,
        n_resamples=int(n_resamples),
        seed=int(seed),
    )


def has_noise_reps(episodes: Sequence[EpisodeRecord]) -> bool:
    """Whether any record is a planner-noise repetition (noise_rep > 0)."""
    return any(r.noise_rep for r in episodes)


__all__ = ["DEFAULT_N_FOR_FLOOR", "VarianceSplit", "has_noise_reps", "variance_components", "variance_split"]
