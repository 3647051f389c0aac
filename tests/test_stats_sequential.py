"""The group-sequential design of mbq.stats.sequential: exact boundaries, error rates by simulation.

Tolerances come from the simulation's own binomial error: a rejection share over n studies whose true
rate is alpha has sd sqrt(alpha (1 - alpha) / n); a rate 'at most alpha' must stay below alpha + 3 sd.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy import stats as sps

from mbq.errors import InputError
from mbq.stats import sequential as sq
from mbq.stats.power import critical_counts

ALPHA = 0.05
N_SIM = 4000
LOOKS = (20, 40, 60, 80, 100)


def _bound(rate: float, n: int) -> float:
    return rate + 3 * math.sqrt(rate * (1 - rate) / n)


def test_one_look_is_the_fixed_sign_test():
    d = sq.SequentialDesign((60,), ALPHA)
    for k in range(0, 61):
        (c,) = sq.lower_boundaries([k], 0.5, d.tail_spend)
        assert c == critical_counts(np.array([k]), ALPHA)[0], k


def test_boundaries_hold_their_spending_exactly_by_enumeration():
    # every sign sequence of the discordant pairs of a small k-path, enumerated
    d = sq.SequentialDesign((4, 8, 12), 0.2, spending=sq.POCOCK)
    ks = (3, 7, 11)
    spend = d.tail_spend
    c = sq.lower_boundaries(ks, 0.5, spend)
    crossed_by = np.zeros(3)
    for signs in itertools.product((0, 1), repeat=ks[-1]):
        s = np.cumsum(signs)
        for j, k in enumerate(ks):
            if s[k - 1] <= c[j]:
                crossed_by[j:] += 0.5 ** ks[-1]
                break
    assert np.all(crossed_by <= np.array(spend) + 1e-12)
    # and each boundary is the largest one that does: one more would overspend its look
    for j in range(3):
        more = list(c)
        more[j] += 1
        total = 0.0
        for signs in itertools.product((0, 1), repeat=ks[-1]):
            s = np.cumsum(signs)
            if any(s[k - 1] <= more[i] for i, k in enumerate(ks[: j + 1])):
                total += 0.5 ** ks[-1]
        assert total > spend[j], j


@pytest.mark.parametrize("q", [0.05, 0.25, 0.5])
def test_type_one_error_at_most_alpha_at_three_discordance_rates(q):
    d = sq.SequentialDesign(LOOKS, ALPHA)
    r = sq.simulate(d, q, 0.0, N_SIM, np.random.default_rng(11), naive=False)
    assert r.reject_rate <= _bound(ALPHA, N_SIM), r


def test_naive_peeking_exceeds_alpha():
    d = sq.SequentialDesign(LOOKS, ALPHA)
    r = sq.simulate(d, 0.5, 0.0, N_SIM, np.random.default_rng(12))
    assert r.naive_reject_rate > _bound(ALPHA, N_SIM), r
    assert r.reject_rate <= _bound(ALPHA, N_SIM), r


def test_power_close_to_the_fixed_test_and_fewer_pairs():
    d = sq.SequentialDesign(LOOKS, ALPHA)
    r = sq.simulate(d, 0.3, 0.18, N_SIM, np.random.default_rng(13), naive=False)
    se = math.sqrt(r.fixed_power * (1 - r.fixed_power) / N_SIM)
    assert r.reject_rate >= r.fixed_power - 0.03 - 3 * se, r
    assert r.mean_pairs < 0.9 * LOOKS[-1], r
    assert r.correct_direction_rate == pytest.approx(r.reject_rate, abs=0.002)


def test_repeated_intervals_cover_the_truth_at_every_look():
    # pi inside the RCI at every look <=> neither one-sided design at the true pi is crossed
    d = sq.SequentialDesign(LOOKS, ALPHA)
    q, delta = 0.4, 0.16
    pi = 0.5 + delta / (2 * q)
    K, S = sq.simulate_paths(d, q, delta, N_SIM, np.random.default_rng(14))
    spend = d.tail_spend
    miss = 0
    for ks, ss in zip(K, S):
        ks = tuple(int(x) for x in ks)
        miss += any(sq._crossed_low(pi, spend, ks[: j + 1], int(ss[j])) or sq._crossed_high(pi, spend, ks[: j + 1], int(ss[j]))
                    for j in range(len(LOOKS)) if ks[j])
    assert miss / N_SIM <= _bound(ALPHA, N_SIM)
    # and the bisected ends are those of the crossing rule
    lo, hi = sq.repeated_ci(d, K[0], int(S[0, -1]))
    assert not sq._crossed_low(hi - 1e-6, spend, tuple(map(int, K[0])), int(S[0, -1]))
    assert sq._crossed_low(min(1.0, hi + 1e-6), spend, tuple(map(int, K[0])), int(S[0, -1])) or hi == 1.0


def test_futility_stops_a_null_comparison_and_keeps_type_one_error():
    d = sq.SequentialDesign(LOOKS, ALPHA, delta=0.2, discordance=0.3)
    r = sq.simulate(d, 0.3, 0.0, N_SIM, np.random.default_rng(15), naive=False)
    assert r.futility_rate > 0.5 and r.mean_pairs < LOOKS[-1]
    assert r.reject_rate <= _bound(ALPHA, N_SIM)


def test_sequential_test_stops_and_reports_saved_pairs():
    d = sq.SequentialDesign((20, 40, 60), ALPHA)
    res = sq.sequential_test(d, [2, 18], [0, 1])
    assert res.stopped and res.decision == sq.A_BETTER and res.stop_look == 2
    assert res.pairs_used == 40 and res.pairs_saved == 20
    row = res.rows[-1]
    assert row.a_only >= row.upper and 0.5 < row.pi_low < row.pi_high <= 1
    going = sq.sequential_test(d, [3], [2])
    assert not going.stopped and going.stop_look is None and going.decision == sq.UNDECIDED
    last = sq.sequential_test(d, [3, 6, 9], [2, 5, 8])
    assert last.stopped and last.stop_look == 3 and last.decision == sq.UNDECIDED and last.pairs_saved == 0


def test_bad_designs_are_input_errors():
    with pytest.raises(InputError, match="increasing"):
        sq.SequentialDesign((20, 20))
    with pytest.raises(InputError, match="both"):
        sq.SequentialDesign((20, 40), delta=0.1)
    with pytest.raises(InputError, match="spending"):
        sq.SequentialDesign((20, 40), spending="haybittle")
    with pytest.raises(InputError, match="non-decreasing"):
        sq.sequential_test(sq.SequentialDesign((20, 40)), [3, 2], [0, 0])


def test_spending_reaches_alpha_and_obf_spends_little_early():
    t = np.array([0.2, 0.5, 1.0])
    obf = sq.tail_spending(t, ALPHA)
    assert obf[-1] == pytest.approx(ALPHA / 2) and obf[0] < 1e-4
    assert sq.tail_spending(t, ALPHA, sq.POCOCK)[-1] == pytest.approx(ALPHA / 2)
    # the O'Brien-Fleming type matches its closed form
    assert obf[1] == pytest.approx(1 - sps.norm.cdf(sps.norm.ppf(1 - ALPHA / 4) / math.sqrt(0.5)))


def test_delta_interval_is_the_range_over_both_boxes():
    rng = np.random.default_rng(3)
    for _ in range(200):
        pl, ph = np.sort(rng.uniform(0, 1, 2))
        ql, qh = np.sort(rng.uniform(0, 1, 2))
        lo, hi = sq.delta_interval(pl, ph, ql, qh)
        P, Q = np.meshgrid(np.linspace(pl, ph, 41), np.linspace(ql, qh, 41))
        vals = Q * (2 * P - 1)
        assert lo == pytest.approx(vals.min(), abs=1e-12) and hi == pytest.approx(vals.max(), abs=1e-12)


def test_discordance_bounds_hold_at_every_look_together():
    d = sq.SequentialDesign(LOOKS, ALPHA, q_alpha=0.05)
    q = 0.2
    K, _ = sq.simulate_paths(d, q, 0.0, N_SIM, np.random.default_rng(16))
    level = 1 - d.q_alpha / len(LOOKS)
    miss = 0
    for ks in K:
        miss += any(not (lo <= q <= hi) for lo, hi in (sq.q_bounds(int(k), n, level) for k, n in zip(ks, LOOKS)))
    assert miss / N_SIM <= _bound(d.q_alpha, N_SIM)


def test_no_discordant_pair_decides_smaller_once_the_bound_is_below_delta():
    d = sq.SequentialDesign((15, 30, 45), ALPHA, delta=0.2, discordance=0.25)
    res = sq.sequential_test(d, [0, 0, 0], [0, 0, 0])
    assert res.decision == sq.SMALLER and res.stop_look == 2  # 0 of 15: q < 0.35; 0 of 30: q < 0.2
    row = res.rows[-1]
    assert row.q_high < 0.2 and (row.delta_low, row.delta_high) == pytest.approx((-row.q_high, row.q_high))


def test_boundaries_rise_with_pi0_so_bisection_finds_the_interval_ends():
    d = sq.SequentialDesign(LOOKS, ALPHA)
    K, _ = sq.simulate_paths(d, 0.3, 0.0, 25, np.random.default_rng(17))
    grid = np.linspace(0.01, 0.99, 99)
    for ks in K:
        c = np.array([sq.lower_boundaries(ks, p, d.tail_spend) for p in grid])  # (grid, looks)
        assert np.all(np.diff(c, axis=0) >= 0)
