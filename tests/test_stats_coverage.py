"""Coverage of the report's intervals: thousands of synthetic studies with known success rates.

Each check draws STUDIES studies from a stated model, builds every study's nominal 95 % interval with
the function the report uses, and asserts that the share covering the truth lies in [0.93, 0.97]
(the binomial sd of a share near 0.95 over 4000 studies is 0.0034, so a correct interval lands there
with overwhelming probability and a wrong one, e.g. the old normal approximation over 3 seeds at
about 0.80, does not). Settings are where the claimed coverage is achievable; the regimes where an
interval is conservative are checked as such (coverage >= 0.95) and named in the module docstring
of mbq.stats.intervals.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as sps

from mbq.stats import intervals as I
from mbq.stats.paired import bootstrap_mean_ci, paired_delta

STUDIES = 4000
LO, HI = 0.93, 0.97


def covered(lo, hi, truth) -> float:
    eps = 1e-12
    return float(np.mean((lo <= truth + eps) & (truth - eps <= hi)))


def test_wilson_equals_scipy():
    for k, n in [(0, 10), (10, 10), (3, 7), (25, 50), (1, 200), (199, 200)]:
        ref = sps.binomtest(k, n).proportion_ci(confidence_level=0.9, method="wilson")
        lo, hi = I.wilson_interval(k, n, 0.9)
        assert (float(lo), float(hi)) == pytest.approx((ref.low, ref.high), abs=1e-12)


def test_per_variant_wilson_over_episodes_covers():
    """Independent episodes (mbq's own runs: a seed only draws start-goal pairs), n in {30, 50, 100, 200}."""
    rng = np.random.default_rng(1)
    p = rng.uniform(0.05, 0.95, STUDIES)
    n = rng.choice([30, 50, 100, 200], STUDIES)
    k = rng.binomial(n, p)
    lo, hi = I.wilson_interval(k, n)
    assert LO <= covered(lo, hi, p) <= HI
    assert np.all(hi > lo)  # never zero-width, also at 0 or n successes


def _seed_studies(rng, k, n, phi):
    """k seeds of n episodes; seed rates Beta with mean p and concentration phi (inf: no spread)."""
    p = rng.uniform(0.1, 0.9, STUDIES)
    if np.isinf(phi):
        ps = np.repeat(p[:, None], k, axis=1)
    else:
        ps = rng.beta(p[:, None] * phi, (1 - p[:, None]) * phi, size=(STUDIES, k))
    return p, rng.binomial(n, ps), np.full((STUDIES, k), n)


@pytest.mark.parametrize("k,n,phi", [(3, 30, np.inf), (3, 30, 20.0), (3, 10, 20.0), (5, 50, 10.0)])
def test_run_level_seed_t_interval_covers(k, n, phi):
    """Run-level interval over seeds: 3-5 seeds, with (phi finite) and without a spread between seeds."""
    p, s, m = _seed_studies(np.random.default_rng(k * 100 + n), k, n, phi)
    mean, lo, hi, agree = I.seed_t_interval(s, m)
    assert LO <= covered(lo, hi, p) <= HI
    assert np.all(hi > lo)
    # the old normal approximation (mean +- 1.96 sd / sqrt(k)) undercovers here: the test can tell
    sd = (s / m).std(axis=1, ddof=1)
    h = 1.96 * sd / np.sqrt(k)
    if k == 3:
        assert covered(mean - h, mean + h, p) < 0.90


def test_run_level_two_seeds_is_conservative_not_zero_width():
    """With 2 seeds t has 1 degree of freedom: coverage is above nominal; all-agree studies get Wilson."""
    p, s, m = _seed_studies(np.random.default_rng(7), 2, 30, 20.0)
    mean, lo, hi, agree = I.seed_t_interval(s, m)
    assert covered(lo, hi, p) >= 0.95
    assert agree.any() and np.all(hi[agree] > lo[agree])


def _paired_studies(rng, n, p12, p21):
    x = np.array([rng.multinomial(int(nn), [a, b, 1 - a - b]) for nn, a, b in zip(n, p12, p21)])
    return x[:, 0], x[:, 1]


def test_paired_score_interval_covers():
    """Paired units n in {30, 50, 100}; discordance rate q ~ U(0.1, 0.6), A's share of it ~ U(0, 1)."""
    rng = np.random.default_rng(3)
    n = rng.choice([30, 50, 100], STUDIES)
    q = rng.uniform(0.1, 0.6, STUDIES)
    pi = rng.uniform(0, 1, STUDIES)
    b, c = _paired_studies(rng, n, q * pi, q * (1 - pi))
    lo, hi = I.paired_score_interval(b, c, n)
    assert LO <= covered(lo, hi, q * (2 * pi - 1)) <= HI


def test_paired_score_interval_with_few_and_zero_discordant_pairs():
    """30 pairs, P(A only) = 0.04, P(B only) = 0.01: a fifth of the studies has no discordant pair.

    The score interval keeps (exceeds: it is conservative here) its coverage, in the 0-discordant
    studies too; the percentile bootstrap's [0, 0] misses the true +0.03 in every one of them.
    """
    rng = np.random.default_rng(4)
    n = np.full(STUDIES, 30)
    b, c = _paired_studies(rng, n, np.full(STUDIES, 0.04), np.full(STUDIES, 0.01))
    truth = 0.03
    zero = (b + c) == 0
    assert 0.15 < zero.mean() < 0.30
    lo, hi = I.paired_score_interval(b, c, n)
    assert covered(lo, hi, truth) >= LO
    assert covered(lo[zero], hi[zero], truth) == 1.0
    assert np.all(hi[zero] - lo[zero] > 0.2)
    # the bootstrap beside it, on the first 1000 studies (its coverage is bounded by 1 - P(0 discordant))
    boot = []
    for bb, cc in zip(b[:1000], c[:1000]):
        d = np.concatenate([np.ones(bb), -np.ones(cc), np.zeros(30 - bb - cc)])
        boot.append((0.0, 0.0) if not d.any() else bootstrap_mean_ci(d, n_resamples=400))
    blo, bhi = np.array(boot).T
    assert covered(blo, bhi, truth) < 0.85


def test_paired_delta_reports_the_score_interval_beside_the_bootstrap():
    r = paired_delta(np.ones(30, int), np.ones(30, int))
    assert (r.ci_low, r.ci_high) == pytest.approx((-3.8415 / 33.8415, 3.8415 / 33.8415), abs=1e-3)
    assert (r.boot_low, r.boot_high) == (None, None)  # a zero-width bootstrap is never reported
    assert r.ci_method == I.PAIRED_SCORE
