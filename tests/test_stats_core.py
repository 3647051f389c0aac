"""mbq.stats: hand-worked cases, scipy cross-checks, reproducibility and the degenerate cases."""

from __future__ import annotations

import itertools
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats as sps

import mbq.stats as S
from mbq.errors import InputError, UnknownNameError
from mbq.records import EpisodeRecord, RunRecord, VariantInfo
from mbq.stats import paired as paired_mod

A = VariantInfo("uniform_int4", "h_u4", "uniform", 4, 4, aliases=("ret0_tail",))
B = VariantInfo("mixed_int4", "h_m4", "mixed", None, 4)


def ep(v: VariantInfo, budget: str, seed: int, episode: int, success: bool, d0: float = 10.0) -> EpisodeRecord:
    return EpisodeRecord(v.name, v.content_hash, budget, seed, episode, success, d0)


# ---------------------------------------------------------------------------------------------- sign test


@pytest.mark.parametrize("k,m", [(3, 0), (0, 3), (5, 2), (1, 9), (10, 10), (1, 0)])
def test_sign_test_matches_scipy_binomtest(k, m):
    assert S.sign_test_p(k, m) == pytest.approx(sps.binomtest(k, k + m, 0.5).pvalue)


def test_sign_test_hand_worked_and_no_discordant_pair():
    assert S.sign_test_p(3, 0) == pytest.approx(0.25)  # 2 * (1/2)^3
    assert S.sign_test_p(4, 1) == pytest.approx(2 * (1 + 5) / 32)
    assert S.sign_test_p(0, 0) == 1.0


# ---------------------------------------------------------------------------------------------- paired delta


def test_paired_delta_hand_worked():
    y_a = np.array([1, 1, 0, 0, 1])
    y_b = np.array([0, 1, 0, 1, 0])
    r = S.paired_delta(y_a, y_b, seed=1, n_resamples=2000)
    assert (r.a_only, r.b_only, r.both, r.neither) == (2, 1, 1, 1)
    assert r.delta == pytest.approx(0.2)
    assert r.success_a == pytest.approx(0.6) and r.success_b == pytest.approx(0.4)
    assert r.p_sign == pytest.approx(1.0)  # binomtest(2, 3): p = 1
    assert -1.0 <= r.ci_low <= r.delta <= r.ci_high <= 1.0
    assert -1.0 <= r.boot_low <= r.delta <= r.boot_high <= 1.0
    # resampled means of 5 values in {-1, 0, 1} are multiples of 1/5
    assert round(r.boot_low * 5) == pytest.approx(r.boot_low * 5) and round(r.boot_high * 5) == pytest.approx(r.boot_high * 5)
    # the score interval solves Tango's statistic = +-z at its ends
    from mbq.stats.intervals import _tango_z

    z = sps.norm.ppf(0.975)
    assert float(_tango_z(2.0, 1.0, 5.0, r.ci_low)) == pytest.approx(z, abs=1e-6)
    assert float(_tango_z(2.0, 1.0, 5.0, r.ci_high)) == pytest.approx(-z, abs=1e-6)


def test_bootstrap_reproducible_and_seed_matters():
    rng = np.random.default_rng(7)
    y_a, y_b = rng.integers(0, 2, 40), rng.integers(0, 2, 40)
    r1 = S.paired_delta(y_a, y_b, seed=11)
    r2 = S.paired_delta(y_a, y_b, seed=11)
    assert (r1.boot_low, r1.boot_high) == (r2.boot_low, r2.boot_high)
    assert r1.seed == 11 and r1.n_resamples == 4000
    cis = {S.paired_delta(y_a, y_b, seed=s, n_resamples=200).boot_low for s in range(8)}
    assert len(cis) > 1  # the seed is really used


def test_bootstrap_agrees_with_scipy_percentile_bootstrap():
    rng = np.random.default_rng(3)
    d = rng.choice([-1.0, 0.0, 1.0], size=60, p=[0.2, 0.5, 0.3])
    lo, hi = S.bootstrap_mean_ci(d, seed=5, n_resamples=4000)
    ref = sps.bootstrap(
        (d,), np.mean, n_resamples=4000, method="percentile", confidence_level=0.95, rng=np.random.default_rng(9)
    ).confidence_interval
    # independent random streams: the quantiles agree to Monte-Carlo precision
    assert lo == pytest.approx(ref.low, abs=0.04) and hi == pytest.approx(ref.high, abs=0.04)


def test_bootstrap_is_independent_of_chunking(monkeypatch):
    d = np.random.default_rng(0).choice([-1.0, 0.0, 1.0], size=37)
    whole = S.bootstrap_mean_ci(d, seed=2, n_resamples=999)
    monkeypatch.setattr(paired_mod, "_CHUNK_ELEMS", 37 * 10)  # 10 resamples per chunk
    assert S.bootstrap_mean_ci(d, seed=2, n_resamples=999) == whole


def test_degenerate_cases():
    zero = S.paired_delta(np.zeros(6, int), np.zeros(6, int))
    assert (zero.delta, zero.boot_low, zero.boot_high, zero.p_sign) == (0.0, None, None, 1.0)
    # no discordant pair: the bootstrap collapses, the score interval is z^2 / (n + z^2) either side
    z2 = sps.norm.ppf(0.975) ** 2
    assert (zero.ci_low, zero.ci_high) == pytest.approx((-z2 / (6 + z2), z2 / (6 + z2)), abs=1e-9)
    same = S.paired_delta(np.ones(4, int), np.ones(4, int))
    assert (same.delta, same.boot_low, same.boot_high, same.p_sign, same.both) == (0.0, None, None, 1.0, 4)
    assert same.ci_low < 0 < same.ci_high
    single = S.paired_delta(np.array([1]), np.array([0]))
    assert (single.n_units, single.delta, single.boot_low, single.boot_high) == (1, 1.0, None, None)
    assert single.ci_low < 1.0 == pytest.approx(single.ci_high)
    assert single.p_sign == 1.0  # one discordant pair: two-sided p = 1
    empty = S.paired_delta(np.array([], int), np.array([], int))
    assert empty.n_units == 0 and empty.delta is None and empty.ci_low is None and empty.p_sign == 1.0
    assert empty.to_dict()["delta"] is None


def test_paired_delta_rejects_bad_input():
    with pytest.raises(InputError):
        S.paired_delta(np.array([1, 0]), np.array([1]))
    with pytest.raises(InputError):
        S.paired_delta(np.array([2, 0]), np.array([1, 0]))
    with pytest.raises(InputError):
        S.paired_delta(np.array([1]), np.array([0]), n_resamples=0)


# ---------------------------------------------------------------------------------------------- units


def test_paired_units_dedup_first_wins_and_pooling():
    eps = [
        ep(A, "bA", 1, 0, True, 5.0),
        ep(A, "bA", 1, 0, False, 5.0),  # duplicate: dropped (first occurrence wins)
        ep(B, "bA", 1, 0, False, 5.0),
        ep(A, "bA", 1, 1, False, 7.0),
        ep(B, "bA", 1, 1, True, 7.0),
        ep(A, "bA", 2, 0, True, 3.0),  # B lacks this unit
        ep(A, "bB", 1, 0, True, 5.0),
        ep(B, "bB", 1, 0, True, 5.0),
    ]
    pu = S.paired_units(eps, A.content_hash, B.content_hash, "bA")
    assert pu.keys == (("bA", 1, 0), ("bA", 1, 1))
    assert pu.y_a.tolist() == [1, 0] and pu.y_b.tolist() == [0, 1]
    assert pu.n_only_a == 1 and pu.n_only_b == 0
    assert pu.dedup.n_dropped == 1 and pu.dedup.n_conflicting == 1
    pooled = S.paired_units(eps, A.content_hash, B.content_hash, None)
    assert pooled.budget == "pooled" and pooled.n == 3  # (bA,1,0), (bA,1,1), (bB,1,0)
    with pytest.raises(InputError, match="one configuration"):
        S.paired_units(eps, A.content_hash, A.content_hash, "bA")


def test_compare_paired_per_budget_and_pooled():
    eps = [ep(A, "bA", 1, e, e < 3) for e in range(5)] + [ep(B, "bA", 1, e, e == 4) for e in range(5)]
    eps += [ep(A, "bB", 1, e, False) for e in range(2)] + [ep(B, "bB", 1, e, e == 0) for e in range(2)]
    c = S.compare_paired(eps, A, B, seed=4, n_resamples=500)
    assert [r.budget for r in c.results] == ["bA", "bB", "pooled"]
    ba, bb, pooled = c.results
    assert ba.stats.delta == pytest.approx((3 - 1) / 5)
    assert bb.stats.delta == pytest.approx(-0.5)
    assert pooled.stats.n_units == 7 and pooled.stats.delta == pytest.approx((3 - 2) / 7)
    assert pooled.stats.a_only == 3 and pooled.stats.b_only == 2
    d = c.to_dict()
    assert d["per_budget"][0]["stats"]["a_only"] == 3 and d["pooled"]["budget"] == "pooled"


def test_matchups_table():
    eps = [ep(A, "bA", 1, e, s) for e, s in enumerate([1, 1, 0, 0])] + [
        ep(B, "bA", 1, e, s) for e, s in enumerate([1, 0, 1, 0])
    ]
    t = S.matchups(eps, A, B)
    row = t.rows[0]
    assert (row.budget, row.n_units, row.a_only, row.b_only, row.both, row.neither) == ("bA", 4, 1, 1, 1, 1)
    assert t.rows[-1].budget == "pooled" and t.rows[-1].n_units == 4


def test_variant_index_aliases_hashes_and_unknown_names():
    idx = S.VariantIndex.build([A, B])
    assert idx.resolve("ret0_tail") is idx.resolve("uniform_int4")
    with pytest.raises(UnknownNameError) as ei:
        idx.resolve("nope")
    assert "mixed_int4" in str(ei.value) and "ret0_tail" in str(ei.value)
    hexed = VariantInfo("fp32", "abcdef0123456789", "full")
    assert S.VariantIndex.build([hexed]).resolve("abcdef01").name == "fp32"


def test_runs_from_episodes():
    eps = [ep(A, "bA", 1, e, e % 2 == 0) for e in range(4)] + [ep(A, "bA", 1, 0, False)]
    (run,) = S.runs_from_episodes(eps)
    assert run.n_episodes == 4 and run.success_rate == pytest.approx(0.5)


# ---------------------------------------------------------------------------------------------- Holm


def test_holm_hand_worked_and_against_definition():
    assert S.holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert S.holm([]) == []
    rng = np.random.default_rng(0)
    for _ in range(20):
        p = rng.uniform(0, 0.3, size=6)
        order = np.argsort(p)
        m = len(p)
        ref = np.empty(m)
        running = 0.0
        for rank, i in enumerate(order):
            running = max(running, min(1.0, (m - rank) * p[i]))
            ref[i] = running
        assert S.holm(p) == pytest.approx(ref.tolist())
    with pytest.raises(InputError):
        S.holm([0.2, 1.5])


# ---------------------------------------------------------------------------------------------- power


def _brute_power(n: int, delta: float, q: float, alpha: float) -> float:
    """Enumerate every outcome sequence of n units (A-only, B-only, tie) and sum P(binomtest p <= alpha)."""
    pa, pb = (q + delta) / 2, (q - delta) / 2
    probs = {"a": pa, "b": pb, "t": 1 - q}
    total = 0.0
    for seq in itertools.product("abt", repeat=n):
        k, m = seq.count("a"), seq.count("b")
        p_seq = math.prod(probs[s] for s in seq)
        if k + m and sps.binomtest(k, k + m, 0.5).pvalue <= alpha:
            total += p_seq
    return total


@pytest.mark.parametrize("n,delta,q,alpha", [(6, 0.3, 0.5, 0.05), (7, -0.4, 0.6, 0.1), (5, 0.5, 0.9, 0.2), (4, 0.1, 0.2, 0.3)])
def test_power_is_exact_against_brute_force(n, delta, q, alpha):
    assert S.sign_test_power(n, delta, q, alpha) == pytest.approx(_brute_power(n, delta, q, alpha), abs=1e-12)


def test_required_units_is_the_smallest_n():
    r = S.required_units(0.3, 0.5, alpha=0.05, power=0.8)
    assert r.achieved_power >= 0.8
    assert S.sign_test_power(r.n_units, 0.3, 0.5, 0.05) == pytest.approx(r.achieved_power)
    assert all(S.sign_test_power(m, 0.3, 0.5, 0.05) < 0.8 for m in range(1, r.n_units))
    # a smaller effect at the same discordance needs more units
    assert S.required_units(0.15, 0.5).n_units > r.n_units


def test_power_windowed_sum_matches_full_sum():
    from mbq.stats import power as pmod

    n, q, pi = 1500, 0.3, 0.6
    k = np.arange(n + 1)
    full = float(np.sum(sps.binom.pmf(k, n, q) * pmod._reject_prob(k, pi, 0.05)))
    assert pmod._power(n, q, pi, 0.05) == pytest.approx(full, abs=1e-14)


def test_power_bad_input():
    with pytest.raises(InputError, match="cannot exceed"):
        S.required_units(0.5, 0.3)
    with pytest.raises(InputError):
        S.required_units(0.0, 0.3)
    with pytest.raises(InputError):
        S.required_units(0.1, 0.3, alpha=1.5)
    with pytest.raises(InputError, match="not reached"):
        S.required_units(0.001, 0.5, max_units=50)


# ---------------------------------------------------------------------------------------------- run level


def test_run_level_ci_hand_worked_and_clipped():
    m, sd, lo, hi, agree = S.run_level_ci([5, 5, 6], [10, 10, 10])
    assert m == pytest.approx(1.6 / 3) and not agree
    assert sd == pytest.approx(math.sqrt(((0.5 - m) ** 2 * 2 + (0.6 - m) ** 2) / 2))
    h = sps.t.ppf(0.975, 2) * sd / math.sqrt(3)  # t with seeds - 1 degrees of freedom, not 1.96
    assert (lo, hi) == pytest.approx((m - h, m + h))
    _, _, lo, hi, _ = S.run_level_ci([10, 8], [10, 10])
    assert hi == 1.0 and lo < 0.9
    _, _, lo, _, _ = S.run_level_ci([0, 1], [10, 10])
    assert lo == 0.0
    # all seeds agree (or one seed): the Wilson interval over the pooled episodes, never zero-width
    w = sps.binomtest(0, 30).proportion_ci(method="wilson")
    assert S.run_level_ci([0, 0, 0], [10, 10, 10]) == pytest.approx((0.0, 0.0, 0.0, w.high, True))
    w = sps.binomtest(3, 10).proportion_ci(method="wilson")
    assert S.run_level_ci([3], [10]) == pytest.approx((0.3, None, w.low, w.high, True))


def test_run_level_summary_groups_by_hash():
    runs = [
        RunRecord("uniform_int4", "h", "bA", 1, 10, 0.1, size_mib=68.1),
        RunRecord("ret0_tail", "h", "bA", 1, 10, 0.1),  # same configuration, same seed: counted once
        RunRecord("uniform_int4", "h", "bA", 2, 10, 0.3),
    ]
    (row,) = S.run_level_summary(runs)
    assert row.n_seeds == 2 and row.mean == pytest.approx(0.2) and row.size_mib == 68.1
    assert (row.n_episodes, row.n_successes) == (20, 4)
    w = sps.binomtest(4, 20).proportion_ci(method="wilson")
    assert (row.ep_low, row.ep_high) == pytest.approx((w.low, w.high))


# ---------------------------------------------------------------------------------------------- mech


def _runs_for_mech():
    rng = np.random.default_rng(1)
    out = []
    for i in range(12):
        sr = float(rng.integers(0, 11)) / 10
        out.append(
            RunRecord(
                f"v{i}", f"hash{i}", "bA", 1, 10, sr, mean_final_dist=40 * (1 - sr) + rng.normal(),
                signals={"div_visual_emb": 2000 * (1 - sr) + 100 * rng.normal(), "div_proprio_emb": float(rng.normal())},
            )
        )
    return out


def test_mech_matches_scipy_and_counts_identical_configurations_once():
    runs = _runs_for_mech()
    res = S.mechanistic(runs, seed=3, n_resamples=1000)
    by = {r.signal: r for r in res.rows}
    x = [r.success_rate for r in runs]
    for sig, vals in (
        ("final_dist", [r.mean_final_dist for r in runs]),
        ("div_visual_emb", [r.signals["div_visual_emb"] for r in runs]),
    ):
        ref = sps.spearmanr(x, vals)
        assert by[sig].rho == pytest.approx(ref.statistic) and by[sig].p_value == pytest.approx(ref.pvalue)
        assert by[sig].ci_low <= by[sig].rho <= by[sig].ci_high
    assert by["div_visual_emb"].rho < -0.5
    # an alias of run 0 (same hash, budget, seed) adds no point
    alias = RunRecord("alias0", "hash0", "bA", 1, 10, 1.0 - runs[0].success_rate, mean_final_dist=0.0)
    res2 = S.mechanistic(runs + [alias], seed=3, n_resamples=1000)
    assert res2.n_points == 12 and res2.n_duplicates_dropped == 1
    assert res2.rows == res.rows
    assert S.mechanistic(runs, seed=3, n_resamples=1000) == res  # reproducible


def test_mech_degenerate():
    runs = [RunRecord("a", "h1", "bA", 1, 10, 0.5, mean_final_dist=1.0), RunRecord("b", "h2", "bA", 1, 10, 0.5, mean_final_dist=2.0)]
    row = S.mechanistic(runs).rows[0]
    assert row.n_points == 2 and row.rho is None  # constant success: rho undefined, not NaN in JSON
    with pytest.raises(InputError):
        S.mechanistic([])


def test_spearman_bootstrap_rank_helper_matches_scipy():
    from mbq.stats import mech

    rng = np.random.default_rng(0)
    a = rng.integers(0, 4, size=(5, 9)).astype(float)
    b = rng.normal(size=(5, 9))
    got = mech._pearson_rows(mech._rank_rows(a), mech._rank_rows(b))
    for i in range(5):
        assert got[i] == pytest.approx(sps.spearmanr(a[i], b[i]).statistic)


# ---------------------------------------------------------------------------------------------- bins


def test_bins_shared_edges_on_union_of_units():
    # A has units 0..5, B has 3..8: edges come from the union 0..8, each distance once
    eps = [ep(A, "bA", 1, e, e % 2 == 0, d0=float(e)) for e in range(6)]
    eps += [ep(B, "bA", 1, e, True, d0=float(e)) for e in range(3, 9)]
    res = S.difficulty_bins(eps, [A, B], "bA", 3)
    assert res.n_units == 9
    assert res.edges == pytest.approx(tuple(np.quantile(np.arange(9.0), [0, 1 / 3, 2 / 3, 1])))
    # bins (e_i, e_i+1], first closed: distances 0..2 -> 0, 3..5 -> 1 (2.667 < x <= 5.333), 6..8 -> 2
    assert res.units_per_bin == (3, 3, 3)
    cells = {(c.variant, c.bin): c for c in res.cells}
    assert (cells["uniform_int4", 0].n, cells["uniform_int4", 0].successes) == (3, 2)  # eps 0, 2 succeed
    assert (cells["uniform_int4", 1].n, cells["uniform_int4", 1].successes) == (3, 1)  # ep 4
    assert cells["uniform_int4", 2].n == 0 and cells["uniform_int4", 2].success is None
    assert (cells["mixed_int4", 1].n, cells["mixed_int4", 2].n) == (3, 3)


def test_bins_protocol_defaults():
    eps = [ep(A, b, 1, e, True, d0=float(e)) for b in ("bA", "bB") for e in range(6)]
    res = S.difficulty_bins_all(eps, [A])
    assert [(r.budget, r.n_bins) for r in res] == [("bA", 3), ("bB", 2)]
    with pytest.raises(InputError):
        S.difficulty_bins(eps, [B], "bA")


# ---------------------------------------------------------------------------------------------- study table


def test_study_table_default_comparisons_and_holm():
    u8 = VariantInfo("uniform_int8", "hu8", "uniform", 8, 8)
    m8 = VariantInfo("mixed_int8", "hm8", "mixed", None, 8)
    e6p4 = VariantInfo("e6p4", "he6p4", "asymmetric", 6, 4)
    ret = VariantInfo("ret50_tail", "hret", "retention", retention_pct=50)
    rng = np.random.default_rng(0)
    eps = []
    for v in (A, B, u8, m8, e6p4, ret):
        for e in range(8):
            eps.append(ep(v, "bA", 1, e, bool(rng.integers(0, 2))))
    for v in (A, B):
        for e in range(4):
            eps.append(ep(v, "bB", 1, e, bool(rng.integers(0, 2))))
    idx = S.VariantIndex.build([A, B, u8, m8, e6p4, ret])
    comps = [(k, a.name, b.name, bud) for k, a, b, bud in S.default_comparisons(eps, idx)]
    assert comps == [
        ("mixed_vs_uniform", "mixed_int8", "uniform_int8", "bA"),
        ("mixed_vs_uniform", "mixed_int4", "uniform_int4", "bA"),
        ("asymmetric", "e6p4", "uniform_int4", "bA"),
        ("asymmetric", "e6p4", "mixed_int4", "bA"),
        ("mixed_vs_uniform", "mixed_int4", "uniform_int4", "bB"),
    ]
    t = S.study_table(eps, idx, n_resamples=200)
    raw = [r.result.stats.p_sign for r in t.rows]
    assert [r.p_holm for r in t.rows] == pytest.approx(S.holm(raw))
    assert all(r.p_holm >= r.result.stats.p_sign for r in t.rows)


# ---------------------------------------------------------------------------------------------- purity


def test_stats_core_is_pure():
    code = (
        "import sys, mbq.stats, mbq.stats.power, mbq.stats.study, mbq.ingest.original; "
        "bad = [m for m in ('typer', 'rich', 'sqlmodel', 'sqlalchemy', 'mbq.db', 'matplotlib') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_sources_are_never_mixed():
    eps = [ep(A, "bA", 1, 0, True), ep(B, "bA", 1, 0, False)]
    other = [EpisodeRecord(B.name, B.content_hash, "bA", 1, 0, True, 10.0, source="import:x.csv")]
    with pytest.raises(InputError, match="--source"):
        S.paired_units(eps + other, A.content_hash, B.content_hash, "bA")
    with pytest.raises(InputError, match="sources"):
        S.difficulty_bins(eps + other, [A, B], "bA")
    assert S.single_source(eps) == "mbq"


@pytest.mark.parametrize("alpha", [0.01, 0.05, 0.2])
def test_power_rejection_region_equals_binomtest(alpha):
    from mbq.stats.power import critical_counts

    ks = np.arange(0, 36)
    c = critical_counts(ks, alpha)
    for k, ck in zip(ks.tolist(), c.tolist()):
        for x in range(k + 1):
            rejects = k > 0 and sps.binomtest(x, k, 0.5).pvalue <= alpha
            assert rejects == (ck >= 0 and (x <= ck or x >= k - ck)), (k, x, ck)


def test_duplicate_count_is_about_the_compared_variants():
    other = VariantInfo("fp32", "h_fp", "full")
    eps = [ep(A, "bA", 1, 0, True), ep(B, "bA", 1, 0, False), ep(other, "bA", 1, 0, True), ep(other, "bA", 1, 0, True)]
    r = S.paired_result(eps, A, B, "bA", n_resamples=10)
    assert r.n_duplicates_dropped == 0
    r = S.paired_result(eps + [ep(B, "bA", 1, 0, True)], A, B, "bA", n_resamples=10)
    assert r.n_duplicates_dropped == 1 and r.stats.b_only == 0 and r.stats.a_only == 1  # first B record kept


def _episodes_for_mech(n_seeds=4, per_seed=40):
    rng = np.random.default_rng(2)
    out = []
    for s in range(1, n_seeds + 1):
        for e in range(per_seed):
            div = float(rng.uniform(0, 100))
            ok = bool(rng.random() < 1 - div / 100)
            out.append(EpisodeRecord("v", "hv", "bA", s, e, ok, 10.0, final_dist=2.0 if ok else 9.0,
                                     signals={"div_visual_emb": div}))
    return out


def test_mech_episode_level_with_a_cluster_bootstrap_over_seeds():
    eps = _episodes_for_mech()
    runs = S.runs_from_episodes(eps)
    res = S.mechanistic(runs, eps, seed=1, n_resamples=500)
    by = {r.signal: r for r in res.rows}
    v = by["div_visual_emb"]
    ref = sps.spearmanr([float(r.success) for r in eps], [r.signals["div_visual_emb"] for r in eps])
    assert v.ep_rho == pytest.approx(ref.statistic) and v.n_episodes == 160 and v.n_clusters == 4
    assert v.ep_ci_low < v.ep_rho < v.ep_ci_high < 0
    # success is final_dist < radius: that row is marked, not presented as a finding
    assert by["final_dist"].definitional and not v.definitional
    assert by["final_dist"].ep_rho == pytest.approx(-1.0)
    # whole seeds are resampled: every resample of a single seed is that seed, so there is no CI
    one = S.mechanistic(S.runs_from_episodes(eps[:40]), eps[:40], n_resamples=100)
    assert {r.signal: r for r in one.rows}["div_visual_emb"].ep_ci_low is None
    # fewer seeds than MIN_CLUSTERS: too few distinct resamples for an interval, so none is reported
    two = S.mechanistic(S.runs_from_episodes(eps[:80]), eps[:80], n_resamples=100)
    row = {r.signal: r for r in two.rows}["div_visual_emb"]
    assert row.n_clusters == 2 and row.ep_rho is not None and row.ep_ci_low is None and row.ep_ci_high is None
    three = S.mechanistic(S.runs_from_episodes(eps[:120]), eps[:120], n_resamples=100)
    assert {r.signal: r for r in three.rows}["div_visual_emb"].ep_ci_low is None
    # the cluster CI is reproducible and depends on its seed
    a = S.spearman_cluster_ci(np.arange(8.0), np.arange(8.0) % 3, np.repeat([1, 2, 3, 4], 2), seed=5, n_resamples=200)
    assert a == S.spearman_cluster_ci(np.arange(8.0), np.arange(8.0) % 3, np.repeat([1, 2, 3, 4], 2), seed=5,
                                      n_resamples=200)
    assert a[3] == 4
