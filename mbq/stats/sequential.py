"""A group-sequential design for paired binary outcomes, exact on the discordant pairs.

Setting. Two variants A and B are run on the same units (pairs). A pair is discordant when exactly
one of them succeeds; S is the number of discordant pairs A wins, K the number of discordant pairs.
The study looks at the data after n_1 < n_2 < ... < n_L pairs (declared before it starts; n_L is the
cap). pi = P(A wins | discordant) and delta = P(A only) - P(B only) = q (2 pi - 1), q the discordance
rate. No difference (delta = 0) is pi = 1/2.

Why it is exact for every discordance rate. Under pi = pi0, given the discordant counts k_1 <= ... <= k_L
at the looks, the A-wins S_j form a binomial random walk whose increments are
Bin(k_j - k_{j-1}, pi0), whatever q is and however it varies. Every boundary below is computed
conditionally on the k's seen up to its look (a look's boundary never depends on later counts), so
each probability bound holds conditionally on the k-path and hence unconditionally.

Boundaries (one-sided, per tail). For a tail spending function a(t), t_j = n_j / n_L the planned
information fraction, the lower boundary c_j at look j is the largest c with

    P(S_i <= c_i for some i <= j | k_1..k_j, pi0) <= a(t_j),

computed by the exact recursion over the distribution of S_j on the paths that have not crossed
(convolve with the Bin(k_j - k_{j-1}, pi0) increment, remove the mass at or below c_j). A boundary
that cannot be placed (too few discordant pairs) is -1 and its unspent alpha stays for later looks.
The upper tail at pi0 is the mirror: S_j >= k_j - c_j where c_j is the lower boundary of K - S at
1 - pi0.

Spending: Lan-DeMets spending functions of the two-sided alpha, half per tail:
O'Brien-Fleming type a(t) = 1 - Phi(z_{1 - alpha/4} / sqrt(t)) (two-sided 2 - 2 Phi(z_{1-alpha/2}/sqrt t)
split in halves), or Pocock type a(t) = (alpha/2) log(1 + (e - 1) t).

Decisions at look j (the first look at which one applies stops the comparison):
- efficacy ("A better" / "B better"): S_j at or beyond the pi0 = 1/2 boundary of its tail. The
  probability of any efficacy decision under no difference is at most alpha (each tail alpha/2).
- futility ("smaller than delta", non-binding, only with a declared smallest difference delta_min
  and a discordance prior q0), either of:
  (a) the repeated confidence interval for pi lies strictly inside (1 - pi_min, pi_min),
      pi_min = 1/2 + delta_min / (2 q0), i.e. |delta| < delta_min where q = q0;
  (b) the discordance rate's upper bound q_high (below) is under delta_min: since |delta| <= q, the
      difference is then smaller than delta_min whatever pi is (this decides comparisons whose
      variants agree on nearly every pair, where (a) has no discordant pairs to work with). It stops a
      comparison with |delta| >= delta_min with probability at most q_alpha / 2 over all looks.
  Being non-binding (the efficacy boundaries ignore it), futility can only lower the type-I error.
- otherwise "undecided" at the last look.

Intervals: repeated confidence intervals (Jennison & Turnbull) by test inversion. At look j the RCI for
pi is every pi0 at which neither one-sided design at pi0 has been crossed by S_j:
{pi0 : S_j > c_j(pi0) and S_j < k_j - c_j^mirror(pi0)}. The chance that the true pi lies outside the RCI
at ANY look is at most alpha, so the RCI at the stopping look (data-dependent) keeps 1 - alpha
coverage. The ends are found by bisection (the boundaries rise with pi0). For the discordance rate q,
Clopper-Pearson bounds [q_low, q_high] at level 1 - q_alpha / L per look (Bonferroni over the L looks:
all hold together with probability >= 1 - q_alpha). The delta-scale interval is the range of
q (2 pi - 1) over both boxes, so it covers delta at every look with probability >= 1 - alpha - q_alpha
(conservative; with no discordant pair it is [-q_high, q_high]).

The naive rule (`naive_rejects`): reject when the fixed-sample sign test gives p <= alpha at any look;
it is here only to be simulated beside the design (its type-I error exceeds alpha).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import stats as sps

from mbq.errors import InputError
from mbq.stats._result import Result

OBRIEN_FLEMING = "obrien-fleming"
POCOCK = "pocock"
SPENDING = (OBRIEN_FLEMING, POCOCK)

A_BETTER = "A better"
B_BETTER = "B better"
SMALLER = "smaller than delta"
UNDECIDED = "undecided"

_TOL = 1e-12  # slack on the spending comparison (float sums of binomial masses)
_BISECT = 40


def tail_spending(t: np.ndarray, alpha: float, kind: str = OBRIEN_FLEMING) -> np.ndarray:
    """Cumulative alpha spent in ONE tail by information fraction t (array in [0, 1]); a(1) = alpha/2."""
    t = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0)
    if kind == OBRIEN_FLEMING:
        z = sps.norm.ppf(1 - alpha / 4)
        with np.errstate(divide="ignore"):
            out = np.where(t > 0, sps.norm.sf(z / np.sqrt(np.maximum(t, 1e-300))), 0.0)
        return np.where(t >= 1, alpha / 2, out)
    if kind == POCOCK:
        return (alpha / 2) * np.log1p((math.e - 1) * t)
    raise InputError(f"unknown spending function {kind!r}; valid: {', '.join(SPENDING)}")


@dataclass(frozen=True)
class SequentialDesign(Result):
    """A declared design: cumulative pairs at each look, two-sided alpha, spending, optional futility.

    looks: increasing pair counts, the last one the cap. delta, discordance: the smallest difference of
    interest and the discordance prior (both or neither; they switch the futility rule on).
    """

    looks: tuple[int, ...]
    alpha: float = 0.05
    spending: str = OBRIEN_FLEMING
    delta: float | None = None
    discordance: float | None = None
    q_alpha: float = 0.01  # error of the discordance-rate bounds, over all looks together

    def __post_init__(self) -> None:
        looks = tuple(int(n) for n in self.looks)
        object.__setattr__(self, "looks", looks)
        if not looks or any(n < 1 for n in looks) or any(b <= a for a, b in zip(looks, looks[1:])):
            raise InputError(f"looks must be increasing positive pair counts, got {list(looks)}")
        if not (0 < self.alpha < 1):
            raise InputError(f"alpha must lie in (0, 1), got {self.alpha}")
        if not (0 < self.q_alpha < 1):
            raise InputError(f"q_alpha must lie in (0, 1), got {self.q_alpha}")
        if self.spending not in SPENDING:
            raise InputError(f"unknown spending function {self.spending!r}; valid: {', '.join(SPENDING)}")
        if (self.delta is None) != (self.discordance is None):
            raise InputError("give both the smallest difference of interest and the discordance prior, or neither")
        if self.delta is not None:
            if not (0 < self.discordance <= 1):
                raise InputError(f"the discordance prior must lie in (0, 1], got {self.discordance}")
            if not (0 < self.delta <= self.discordance):
                raise InputError(f"the smallest difference must lie in (0, discordance prior], got {self.delta}")

    @property
    def fractions(self) -> tuple[float, ...]:
        return tuple(n / self.looks[-1] for n in self.looks)

    @property
    def tail_spend(self) -> tuple[float, ...]:
        """Cumulative one-tail alpha by each look."""
        return tuple(float(x) for x in tail_spending(np.array(self.fractions), self.alpha, self.spending))

    @property
    def pi_min(self) -> float | None:
        """pi of the smallest difference at the discordance prior (None: no futility rule, or pi_min >= 1)."""
        if self.delta is None:
            return None
        p = 0.5 + self.delta / (2 * self.discordance)
        return p if p < 1 else None


@lru_cache(maxsize=100_000)
def _step(pi0: float, spend: tuple[float, ...], ks: tuple[int, ...]) -> tuple[int, np.ndarray]:
    """(c_j, mass of S_j over 0..k_j on the paths not crossed by look j) for the k-prefix ks."""
    j = len(ks) - 1
    if j == 0:
        prev, k_prev = np.ones(1), 0
    else:
        _, prev = _step(pi0, spend, ks[:-1])
        k_prev = ks[-2]
    dk = ks[-1] - k_prev
    if dk < 0:
        raise InputError(f"discordant counts must not decrease between looks, got {list(ks)}")
    g = np.convolve(prev, sps.binom.pmf(np.arange(dk + 1), dk, pi0)) if dk else prev.copy()
    crossed = max(0.0, 1.0 - float(prev.sum()))
    room = spend[j] - crossed
    cum = np.cumsum(g)
    c = int(np.searchsorted(cum, room * (1 + 1e-9) + _TOL, side="right")) - 1
    c = min(c, ks[-1])
    if c >= 0:
        g = g.copy()
        g[: c + 1] = 0.0
    g.setflags(write=False)
    return c, g


def lower_boundaries(k_path, pi0: float, spend) -> tuple[int, ...]:
    """Lower boundaries c_j (reject 'pi >= pi0' when S_j <= c_j; -1 = none) for discordant counts k_path.

    k_path: (j,) non-decreasing discordant counts at the looks seen so far; spend: cumulative one-tail
    alpha per look (at least j entries). Exact (module docstring).
    """
    ks = tuple(int(k) for k in k_path)
    sp = tuple(float(s) for s in spend)
    return tuple(_step(float(pi0), sp, ks[: i + 1])[0] for i in range(len(ks)))


def _crossed_low(pi0: float, spend: tuple[float, ...], ks: tuple[int, ...], s: int) -> bool:
    """Has S (= s at the last look of ks) crossed the lower boundary of the design at pi0 at that look?"""
    return s <= _step(pi0, spend, ks)[0]


def _crossed_high(pi0: float, spend: tuple[float, ...], ks: tuple[int, ...], s: int) -> bool:
    return (ks[-1] - s) <= _step(1.0 - pi0, spend, ks)[0]


@dataclass(frozen=True)
class LookRow(Result):
    """One look of a comparison: counts, the efficacy boundaries there and the RCI."""

    look: int  # 1-based
    pairs: int
    discordant: int
    a_only: int
    b_only: int
    lower: int  # B better when a_only <= lower (-1: no boundary)
    upper: int  # A better when a_only >= upper (discordant + 1: none)
    pi_low: float
    pi_high: float
    delta_low: float  # over the pi RCI and the discordance bounds (conservative)
    delta_high: float
    q_low: float  # Clopper-Pearson bounds of the discordance rate (level 1 - q_alpha / looks)
    q_high: float
    decision: str  # what this look decides (UNDECIDED: go on)


@dataclass(frozen=True)
class SequentialResult(Result):
    """The outcome of a sequential comparison on the looks reached so far."""

    design: SequentialDesign
    rows: tuple[LookRow, ...]
    stopped: bool  # a decision was reached (or the last look was passed)
    decision: str
    stop_look: int | None  # 1-based look that decided, None while still going
    pairs_used: int
    pairs_saved: int  # cap - pairs used, when stopped
    interval: str = ("repeated confidence interval: pi exact by test inversion (1 - alpha); delta over it and the "
                     "discordance bounds (>= 1 - alpha - q_alpha)")

    @property
    def last(self) -> LookRow | None:
        return self.rows[-1] if self.rows else None


def repeated_ci(design: SequentialDesign, k_path, s: int) -> tuple[float, float]:
    """RCI for pi at the last look of k_path, where S = s. (0, 1)-bounded; exact simultaneous coverage."""
    ks = tuple(int(k) for k in k_path)
    if not ks or not ks[-1]:
        return 0.0, 1.0  # no discordant pair: nothing is known about pi
    spend = design.tail_spend
    # pi_high: the largest pi0 whose lower boundary S has not crossed (c_j(pi0) rises with pi0)
    hi = 1.0
    if _crossed_low(1.0, spend, ks, s):
        a, b = 0.0, 1.0
        for _ in range(_BISECT):
            m = (a + b) / 2
            a, b = (a, m) if _crossed_low(m, spend, ks, s) else (m, b)
        hi = a
    lo = 0.0
    if _crossed_high(0.0, spend, ks, s):
        a, b = 0.0, 1.0
        for _ in range(_BISECT):
            m = (a + b) / 2
            a, b = (m, b) if _crossed_high(m, spend, ks, s) else (a, m)
        lo = b
    return lo, hi


@lru_cache(maxsize=100_000)
def q_bounds(k: int, n: int, level: float) -> tuple[float, float]:
    """Two-sided Clopper-Pearson interval for a binomial rate: k of n, coverage >= level."""
    a = 1 - level
    lo = 0.0 if k == 0 else float(sps.beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(sps.beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def _q_level(design: SequentialDesign) -> float:
    return 1 - design.q_alpha / len(design.looks)


def delta_interval(pi_low: float, pi_high: float, q_low: float, q_high: float) -> tuple[float, float]:
    """The range of q (2 pi - 1) over pi in [pi_low, pi_high] and q in [q_low, q_high]."""
    lo_f, hi_f = 2 * pi_low - 1, 2 * pi_high - 1
    return (lo_f * (q_high if lo_f < 0 else q_low), hi_f * (q_high if hi_f > 0 else q_low))


def _decide(design: SequentialDesign, spend, ks: tuple[int, ...], s: int, n: int) -> str:
    if ks[-1] and _crossed_high(0.5, spend, ks, s):
        return A_BETTER
    if ks[-1] and _crossed_low(0.5, spend, ks, s):
        return B_BETTER
    if design.delta is not None and q_bounds(ks[-1], n, _q_level(design))[1] < design.delta:
        return SMALLER
    pm = design.pi_min
    if pm is not None and ks[-1] and _crossed_low(pm, spend, ks, s) and _crossed_high(1.0 - pm, spend, ks, s):
        return SMALLER
    return UNDECIDED


def sequential_test(design: SequentialDesign, a_only, b_only) -> SequentialResult:
    """Apply the design to cumulative counts at the looks reached so far.

    a_only, b_only: (j,) cumulative A-only and B-only wins at looks 1..j (j <= len(design.looks)).
    The comparison stops at the first look whose decision is not UNDECIDED, or at the last look.
    """
    a = [int(x) for x in np.asarray(a_only).ravel()]
    b = [int(x) for x in np.asarray(b_only).ravel()]
    if len(a) != len(b) or len(a) > len(design.looks):
        raise InputError(f"give counts for at most {len(design.looks)} looks, A and B alike (got {len(a)} and {len(b)})")
    if any(x < 0 for x in a + b) or any(y < x for x, y in zip(a, a[1:])) or any(y < x for x, y in zip(b, b[1:])):
        raise InputError("cumulative win counts must be non-negative and non-decreasing")
    spend = design.tail_spend
    rows, decision, stop = [], UNDECIDED, None
    for j in range(len(a)):
        ks = tuple(x + y for x, y in zip(a[: j + 1], b[: j + 1]))
        n, k, s = design.looks[j], ks[-1], a[j]
        if k > n:
            raise InputError(f"look {j + 1}: {k} discordant pairs among {n} pairs")
        c = _step(0.5, spend, ks)[0] if k else -1
        lo, hi = repeated_ci(design, ks, s)
        q_lo, q_hi = q_bounds(k, n, _q_level(design))
        d = _decide(design, spend, ks, s, n)
        d_lo, d_hi = delta_interval(lo, hi, q_lo, q_hi)
        rows.append(LookRow(j + 1, n, k, s, k - s, c, k - c, lo, hi, d_lo, d_hi, q_lo, q_hi, d))
        if d != UNDECIDED:
            decision, stop = d, j + 1
            break
    done = stop is not None or len(a) == len(design.looks)
    if done and stop is None:
        stop = len(design.looks)
    used = design.looks[stop - 1] if stop else (design.looks[len(a) - 1] if a else 0)
    return SequentialResult(design, tuple(rows), done, decision, stop if done else None, used,
                            design.looks[-1] - used if done else 0)


def naive_rejects(k_path, s_path, alpha: float) -> bool:
    """The peeking rule: the fixed-sample two-sided sign test has p <= alpha at some look."""
    for k, s in zip(k_path, s_path):
        k, s = int(k), int(s)
        if k and sps.binomtest(s, k, 0.5).pvalue <= alpha:
            return True
    return False


@dataclass(frozen=True)
class SimulationResult(Result):
    """Simulated studies under one (discordance, delta): rates with their Monte Carlo standard errors."""

    design: SequentialDesign
    discordance: float
    delta: float
    n_studies: int
    reject_rate: float  # efficacy decisions (either direction)
    reject_se: float
    correct_direction_rate: float  # efficacy in the sign of delta (= reject_rate / 2-ish at delta = 0)
    futility_rate: float
    mean_pairs: float
    naive_reject_rate: float
    naive_se: float
    fixed_power: float  # exact power of one fixed sign test at the cap (mbq.stats.power)
    stop_look_share: tuple[float, ...]


def simulate_paths(design: SequentialDesign, discordance: float, delta: float, n_studies: int,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative (K, S) at each look for n_studies simulated studies: two (n_studies, L) int arrays."""
    if not (0 < discordance <= 1) or abs(delta) > discordance:
        raise InputError(f"need 0 < discordance <= 1 and |delta| <= discordance, got {discordance}, {delta}")
    pi = 0.5 + delta / (2 * discordance)
    inc = np.diff(np.array((0,) + design.looks))
    dk = rng.binomial(inc[None, :], discordance, size=(n_studies, inc.size))
    ds = rng.binomial(dk, pi)
    return np.cumsum(dk, axis=1), np.cumsum(ds, axis=1)


def simulate(design: SequentialDesign, discordance: float, delta: float, n_studies: int, rng: np.random.Generator,
             *, naive: bool = True) -> SimulationResult:
    """Run n_studies simulated studies of the design (and the naive rule beside it) at (discordance, delta).

    rng: a numpy Generator (the only randomness). Decisions are exact per study (cached boundaries).
    """
    from mbq.stats.power import sign_test_power  # noqa: PLC0415

    K, S = simulate_paths(design, discordance, delta, n_studies, rng)
    spend = design.tail_spend
    L = len(design.looks)
    rej = right = fut = 0
    pairs = 0
    stops = np.zeros(L)
    nrej = 0
    crit = _naive_crit(design, K, S, design.alpha) if naive else None
    for i in range(n_studies):
        ks_all = tuple(int(x) for x in K[i])
        d, j = UNDECIDED, L - 1
        for j in range(L):
            d = _decide(design, spend, ks_all[: j + 1], int(S[i, j]), design.looks[j])
            if d != UNDECIDED:
                break
        stops[j] += 1
        pairs += design.looks[j]
        if d in (A_BETTER, B_BETTER):
            rej += 1
            if (d == A_BETTER and delta > 0) or (d == B_BETTER and delta < 0):
                right += 1
        elif d == SMALLER:
            fut += 1
    if naive:
        nrej = int(crit.sum())
    n = n_studies
    r, nr = rej / n, nrej / n
    return SimulationResult(
        design, discordance, delta, n, r, math.sqrt(max(r * (1 - r), 1e-300) / n), right / n, fut / n, pairs / n,
        nr if naive else float("nan"), math.sqrt(max(nr * (1 - nr), 1e-300) / n) if naive else float("nan"),
        sign_test_power(design.looks[-1], delta, discordance, design.alpha) if delta else design.alpha,
        tuple(float(x) for x in stops / n),
    )


def _naive_crit(design: SequentialDesign, K: np.ndarray, S: np.ndarray, alpha: float) -> np.ndarray:
    """Per study: does the naive rule reject at some look? Vectorised with the fixed test's critical counts."""
    from mbq.stats.power import critical_counts  # noqa: PLC0415

    c = critical_counts(K, alpha)
    hit = (c >= 0) & ((S <= c) | (S >= K - c))
    return hit.any(axis=1)


def clear_cache() -> None:
    """Drop the cached boundaries (they are keyed by k-paths; long simulations fill the cache)."""
    _step.cache_clear()
    q_bounds.cache_clear()


__all__ = [
    "A_BETTER",
    "B_BETTER",
    "OBRIEN_FLEMING",
    "POCOCK",
    "SMALLER",
    "SPENDING",
    "UNDECIDED",
    "LookRow",
    "SequentialDesign",
    "SequentialResult",
    "SimulationResult",
    "clear_cache",
    "delta_interval",
    "q_bounds",
    "lower_boundaries",
    "naive_rejects",
    "repeated_ci",
    "sequential_test",
    "simulate",
    "simulate_paths",
    "tail_spending",
]
