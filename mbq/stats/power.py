"""How many paired units does an exact two-sided sign test need?

Model: each unit is independently discordant with probability q (the discordance rate); a discordant
unit is an A-only win with probability pi, so delta = P(A only) - P(B only) = q (2 pi - 1), i.e.
P(A only) = (q + delta) / 2 and P(B only) = (q - delta) / 2; |delta| <= q is required.

With n units, the number of discordant pairs K ~ Binomial(n, q); given K = k, the A-only count
X ~ Binomial(k, pi), and the test rejects at level alpha when its two-sided exact p value
min(1, 2 P(Bin(k, 1/2) <= min(X, k - X))) <= alpha (the p value scipy.stats.binomtest gives for p = 1/2).
Power(n) = sum_k P(K = k) P(reject | k), summed exactly over every k (for n > 1000 over the k within
12 standard deviations of n q, plus a margin: the mass left out is below 1e-30).

Power is not monotone in n (the discreteness of the test makes it saw-toothed); the answer is the
smallest n whose power reaches the target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

from mbq.errors import InputError
from mbq.stats._result import Result

DEFAULT_MAX_UNITS = 20_000
_EXACT_UP_TO = 1000


def critical_counts(k: np.ndarray, alpha: float) -> np.ndarray:
    """Largest c with 2 P(Bin(k, 1/2) <= c) <= alpha and c < k/2, per k (array); -1 where none exists.

    The test rejects when X <= c or X >= k - c.
    """
    k = np.asarray(k, dtype=np.int64)
    half = alpha / 2.0
    c = sps.binom.ppf(half, k, 0.5)  # smallest x with cdf(x) >= alpha/2
    c = np.where(np.isnan(c), -1, c).astype(np.int64)
    cdf_c = sps.binom.cdf(c, k, 0.5)
    c = np.where(cdf_c <= half, c, c - 1)
    c = np.minimum(c, (k - 1) // 2)  # X = k/2 (and beyond) has p = 1
    return np.maximum(c, -1)


def _reject_prob(k: np.ndarray, pi: float, alpha: float) -> np.ndarray:
    """P(reject | k discordant pairs), per k (array)."""
    c = critical_counts(k, alpha)
    lo = sps.binom.cdf(c, k, pi)
    hi = sps.binom.sf(k - c - 1, k, pi)
    return np.where(c >= 0, lo + hi, 0.0)


def _check(delta: float, discordance: float, alpha: float) -> tuple[float, float]:
    for name, v in (("delta", delta), ("discordance", discordance), ("alpha", alpha)):
        if not math.isfinite(v):
            raise InputError(f"{name} must be a finite number, got {v}")
    if not (0 < discordance <= 1):
        raise InputError(f"the discordance rate must lie in (0, 1], got {discordance}")
    if abs(delta) > discordance + 1e-12:
        raise InputError(
            f"|delta| = {abs(delta)} cannot exceed the discordance rate {discordance} "
            "(delta = P(A only) - P(B only) and the discordance rate = P(A only) + P(B only))"
        )
    if not (0 < alpha < 1):
        raise InputError(f"alpha must lie in (0, 1), got {alpha}")
    p_a = min(discordance, max(0.0, (discordance + delta) / 2))
    return p_a, discordance - p_a


def sign_test_power(n_units: int, delta: float, discordance: float, alpha: float = 0.05) -> float:
    """Exact power of the two-sided sign test on n_units paired units (see the module docstring)."""
    p_a, _ = _check(delta, discordance, alpha)
    n = int(n_units)
    if n < 0:
        raise InputError("the number of units must be non-negative")
    if n == 0:
        return 0.0
    pi = p_a / discordance
    return _power(n, discordance, pi, alpha)


def _power(n: int, q: float, pi: float, alpha: float) -> float:
    if n <= _EXACT_UP_TO or q in (0.0, 1.0):
        k = np.arange(n + 1)
    else:
        sd = math.sqrt(n * q * (1 - q))
        lo = max(0, int(math.floor(n * q - 12 * sd)) - 20)
        hi = min(n, int(math.ceil(n * q + 12 * sd)) + 20)
        k = np.arange(lo, hi + 1)
    w = sps.binom.pmf(k, n, q)
    return float(np.sum(w * _reject_prob(k, pi, alpha)))


@dataclass(frozen=True)
class PowerResult(Result):
    delta: float
    discordance: float
    alpha: float
    target_power: float
    n_units: int  # the smallest n with power >= target_power
    achieved_power: float  # exact power at n_units
    expected_discordant: float  # n_units * discordance
    p_a_only: float
    p_b_only: float
    note: str = "power is saw-toothed in n; a few units more can have slightly less power"


def required_units(
    delta: float,
    discordance: float,
    *,
    alpha: float = 0.05,
    power: float = 0.8,
    max_units: int = DEFAULT_MAX_UNITS,
) -> PowerResult:
    """Smallest number of paired units at which the exact two-sided sign test reaches `power`.

    delta = P(A only) - P(B only); discordance = P(A only) + P(B only). InputError if not reached
    within max_units (e.g. delta = 0).
    """
    p_a, p_b = _check(delta, discordance, alpha)
    if not (0 < power < 1):
        raise InputError(f"power must lie in (0, 1), got {power}")
    if delta == 0:
        raise InputError("with delta = 0 the test has no power beyond alpha; give a non-zero delta")
    pi = p_a / discordance
    # Precompute P(reject | k) for every k once; each n then needs one pmf vector.
    ks = np.arange(max_units + 1)
    r = _reject_prob(ks, pi, alpha)
    for n in range(1, max_units + 1):
        if n <= _EXACT_UP_TO:
            k = ks[: n + 1]
        else:
            sd = math.sqrt(n * discordance * (1 - discordance))
            lo = max(0, int(math.floor(n * discordance - 12 * sd)) - 20)
            hi = min(n, int(math.ceil(n * discordance + 12 * sd)) + 20)
            k = ks[lo : hi + 1]
        pw = float(np.sum(sps.binom.pmf(k, n, discordance) * r[k]))
        if pw >= power:
            return PowerResult(delta, discordance, alpha, power, n, pw, n * discordance, p_a, p_b)
    raise InputError(
        f"power {power} is not reached within {max_units} paired units for delta={delta}, "
        f"discordance={discordance}; raise --max-units or plan for a larger effect"
    )


# The difference and discordance a row's power is computed for when its comparison declares none: the
# size of effect the shipped studies ask about (a 0.2 difference in success rate) at about a quarter of
# pairs discordant, as in the paper study's comparisons.
DEFAULT_DELTA = 0.2
DEFAULT_DISCORDANCE = 0.25
ADEQUATE_POWER = 0.8


@dataclass(frozen=True)
class RowPower(Result):
    """The power a comparison's pairs had, for the declared difference or the stated default."""

    n_units: int
    delta: float
    discordance: float
    alpha: float
    power: float
    declared: bool  # False: DEFAULT_DELTA / DEFAULT_DISCORDANCE

    @property
    def adequate(self) -> bool:
        return self.power >= ADEQUATE_POWER

    def words(self) -> str:
        """'' when adequate, else a sentence a table can print beside the number."""
        if self.adequate:
            return ""
        src = "declared" if self.declared else "default"
        return (f"underpowered: {self.n_units} pairs had {self.power:.0%} power for a {self.delta:g} difference "
                f"({src}, discordance {self.discordance:g}); 'not significant' here does not mean no effect")


def row_power(n_units: int, delta: float | None = None, discordance: float | None = None,
              alpha: float = 0.05) -> RowPower:
    """Exact sign-test power of n_units pairs at (delta, discordance); None = the stated defaults."""
    declared = delta is not None and discordance is not None
    d = float(delta) if declared else DEFAULT_DELTA
    q = float(discordance) if declared else DEFAULT_DISCORDANCE
    return RowPower(int(n_units), d, q, alpha, sign_test_power(int(n_units), d, q, alpha), declared)
