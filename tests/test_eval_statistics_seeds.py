"""Seed-level statistics (pipeline/eval/statistics.py) on constructed outcomes with a known seed variance.

Construction (probit): x_js = 1[mu + tau z_s + omega w_j + e_js > 0], z_s, w_j, e_js ~ N(0, 1) independent: tau is
the training-seed effect, omega the start effect (shared by every network on the same start). The method's true
rate over the seed and start populations is Phi(mu / sqrt(1 + tau^2 + omega^2)). Every construction is seeded.
"""

import math

import numpy as np
import pytest
from scipy import stats

from pipeline.eval.statistics import (PairedComponents, hierarchical_average_margin, hierarchical_bootstrap_diff,
                                      hierarchical_bootstrap_rate, mcnemar_all_seeds, paired_bootstrap_diff,
                                      paired_components, seed_margin_half_width, seed_permutation_margin_test,
                                      seed_permutation_test, seeds_for_margin, variance_components, wilson)

OMEGA = 0.5


def _construct(rng, starts, seeds, mu, tau, w=None):
    w = rng.standard_normal(starts) if w is None else w
    z = rng.standard_normal(seeds)
    e = rng.standard_normal((starts, seeds))
    return (mu + tau * z[None, :] + OMEGA * w[:, None] + e > 0).astype(float)


def _truth(mu, tau):
    return float(stats.norm.cdf(mu / math.sqrt(1 + tau ** 2 + OMEGA ** 2)))


def test_wilson_is_scipys_and_the_old_closed_form():
    for k, n in [(5, 10), (0, 4), (4, 4), (3, 70), (28, 70), (1, 1)]:
        iv = wilson(k, n)
        ci = stats.binomtest(k, n).proportion_ci(method="wilson")
        assert (iv.lo, iv.hi) == pytest.approx((ci.low, ci.high), abs=1e-12)
        z, p = 1.959963984540054, k / n  # the closed form both modules used before
        den, centre = 1 + z * z / n, (p + z * z / (2 * n))
        half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
        assert iv.lo == pytest.approx(max(0.0, centre / den - half), abs=1e-9)
        assert iv.hi == pytest.approx(min(1.0, centre / den + half), abs=1e-9)
    rate, lo, hi = wilson(5, 10)  # unpacks as report.wilson's (rate, lo, hi) tuple did
    assert rate == 0.5 and wilson(5, 10)[1] == lo and lo == pytest.approx(0.2366, abs=1e-4)
    assert math.isnan(wilson(0, 0).estimate)
    with pytest.raises(ValueError):
        wilson(5, 4)


def test_bootstrap_interval_widens_with_the_between_seed_variance():
    widths = {}
    for tau in (0.0, 0.4, 0.8):
        rng = np.random.default_rng(11)
        widths[tau] = np.mean([hierarchical_bootstrap_rate(_construct(rng, 50, 4, 0.0, tau), n_boot=1000,
                                                           seed=r).half_width for r in range(30)])
    assert widths[0.0] < widths[0.4] < widths[0.8]
    assert widths[0.8] > 1.5 * widths[0.0]
    # Averaging seeds per start and resampling starts only (the v4 paired CI) does not widen nearly as much.
    rng = np.random.default_rng(11)
    flat = np.mean([paired_bootstrap_diff(_construct(rng, 50, 4, 0.0, 0.8), np.zeros(50), n_boot=1000,
                                          seed=r).half_width for r in range(30)])
    assert flat < 0.75 * widths[0.8]


def test_bootstrap_covers_the_true_rate_at_about_the_nominal_rate():
    rng = np.random.default_rng(5)
    truth, reps = _truth(0.3, 0.5), 200
    cover, cover_flat = 0, 0
    for r in range(reps):
        x = _construct(rng, 50, 8, 0.3, 0.5)
        iv = hierarchical_bootstrap_rate(x, n_boot=1000, seed=r)
        cover += iv.lo <= truth <= iv.hi
        assert iv.estimate == pytest.approx(x.mean())
        flat = paired_bootstrap_diff(x, np.zeros(50), n_boot=1000, seed=r)  # starts only, seeds averaged
        cover_flat += flat.lo <= truth <= flat.hi
    assert 0.90 <= cover / reps <= 0.99, cover / reps
    assert cover_flat / reps < 0.80  # treating the networks as fixed undercovers badly at this seed variance


def test_paired_difference_covers_the_true_difference_and_keeps_the_pairing():
    rng = np.random.default_rng(8)
    truth, reps, cover = _truth(0.4, 0.5) - _truth(0.0, 0.5), 150, 0
    for r in range(reps):
        w = rng.standard_normal(60)  # the same starts for both methods
        a, b = _construct(rng, 60, 8, 0.4, 0.5, w), _construct(rng, 60, 6, 0.0, 0.5, w)  # unequal seed counts
        iv = hierarchical_bootstrap_diff(a, b, n_boot=1000, seed=r)
        cover += iv.lo <= truth <= iv.hi
    assert 0.88 <= cover / reps <= 0.995, cover / reps
    # Networks that do not differ by seed, the same for both methods: the shared start draw leaves no spread.
    a = np.repeat(_construct(np.random.default_rng(0), 30, 1, 0.0, 0.5), 4, axis=1)
    same = hierarchical_bootstrap_diff(a, a[:, :3].copy(), n_boot=500)
    assert (same.estimate, same.lo, same.hi) == (0.0, 0.0, 0.0)
    # The same 4 networks on both sides, but seed variance: their seeds are resampled on their own, so A - B spreads.
    x = _construct(np.random.default_rng(0), 30, 4, 0.0, 0.8)
    assert hierarchical_bootstrap_diff(x, x.copy(), n_boot=500).half_width > 0.02
    # A = all, B = none: exactly 1.
    full = hierarchical_bootstrap_diff(np.ones((30, 4)), np.zeros((30, 2)), n_boot=500)
    assert (full.estimate, full.lo, full.hi) == (1.0, 1.0, 1.0)
    assert hierarchical_bootstrap_diff(x, 1 - x, seed=3) == hierarchical_bootstrap_diff(x, 1 - x, seed=3)
    with pytest.raises(ValueError):
        hierarchical_bootstrap_diff(np.ones((30, 2)), np.ones((29, 2)))


def test_average_margin_over_tasks_at_the_seed_level():
    rng = np.random.default_rng(2)
    w = rng.standard_normal(40)
    per_task = {t: (_construct(rng, 40, 4, 0.5, 0.3, w), _construct(rng, 40, 4, 0.0, 0.3, w)) for t in "abc"}
    m = hierarchical_average_margin(per_task, n_boot=2000)
    assert m.margin.estimate == pytest.approx(np.mean([a.mean() - b.mean() for a, b in per_task.values()]))
    assert m.margin.lo < m.margin.estimate < m.margin.hi
    assert m.margin.half_width < min(iv.half_width for iv in m.per_task.values())
    up = {"u": (np.ones((20, 4)), np.zeros((20, 4))), "t": (np.ones((20, 2)), np.ones((20, 3)))}
    m = hierarchical_average_margin(up, n_boot=200)
    assert (m.margin.estimate, m.margin.lo, m.margin.hi) == (0.5, 0.5, 0.5)


def test_seed_permutation_test_is_exact_and_holds_its_level_under_seed_variance():
    r = seed_permutation_test(np.ones((30, 4)), np.zeros((30, 4)))  # the most extreme of C(8, 4) = 70 splits
    assert r.exact and r.permutations == 70 and r.estimate == 1.0 and r.p_value == pytest.approx(2 / 70)
    assert seed_permutation_test(np.ones((30, 2)), np.zeros((30, 2))).p_value == pytest.approx(2 / 6)
    x = _construct(np.random.default_rng(0), 30, 4, 0.0, 0.5)
    assert seed_permutation_test(x, x.copy()).p_value == 1.0
    # Under H0 with a large seed effect: the network-level test keeps its level; McNemar over every (seed, start)
    # pair, which holds the networks fixed, does not.
    rng = np.random.default_rng(3)
    perm_rej, pair_rej, reps = 0, 0, 200
    for _ in range(reps):
        w = rng.standard_normal(70)
        a, b = _construct(rng, 70, 4, 0.0, 0.6, w), _construct(rng, 70, 4, 0.0, 0.6, w)
        perm_rej += seed_permutation_test(a, b).p_value < 0.05
        pair_rej += mcnemar_all_seeds(a, b).p_value < 0.05
    assert perm_rej / reps <= 0.08, perm_rej / reps
    assert pair_rej / reps > 0.25, pair_rej / reps
    # ... and it has power against a real difference of the methods.
    rng = np.random.default_rng(4)
    hits = sum(seed_permutation_test(_construct(rng, 70, 4, 1.0, 0.2), _construct(rng, 70, 4, -0.5, 0.2)).p_value
               < 0.05 for _ in range(20))
    assert hits >= 18


def test_seed_permutation_margin_test_exact_and_sampled():
    tasks = {t: (np.ones((10, 2)), np.zeros((10, 2))) for t in "ab"}
    r = seed_permutation_margin_test(tasks)  # 6 x 6 = 36 joint splits; only the two extreme ones reach |1|
    assert r.exact and r.permutations == 36 and r.p_value == pytest.approx(2 / 36)
    many = {t: (np.ones((10, 4)), np.zeros((10, 4))) for t in "abcde"}  # 70^5 splits: sampled
    s = seed_permutation_margin_test(many, n_perm=5000, seed=1)
    assert not s.exact and s.estimate == 1.0 and s.p_value == pytest.approx(1 / 5001)
    assert s == seed_permutation_margin_test(many, n_perm=5000, seed=1)


def test_mcnemar_all_seeds_pools_the_discordant_pairs_of_every_seed():
    a = np.array([[1, 1], [1, 0], [0, 1], [1, 1], [0, 0]])
    b = np.array([[0, 1], [0, 0], [0, 0], [1, 0], [0, 1]])
    r = mcnemar_all_seeds(a, b)  # seed 0: A-only on 0, 1; seed 1: A-only on 2, 3, B-only on 4
    assert (r.a_only, r.b_only) == (4, 1) and r.p_value == pytest.approx(2 * (1 + 5) / 32)
    extra = mcnemar_all_seeds(np.column_stack([a, np.ones(5)]), b)  # a third seed of A alone is not paired
    assert (extra.a_only, extra.b_only) == (4, 1)


def test_variance_components_recover_the_construction():
    rng = np.random.default_rng(0)
    big = _construct(rng, 4000, 200, 0.0, 0.5)
    c = variance_components(big)
    # Between-seed variance of the rate Phi((tau z) / sqrt(1 + omega^2)) over z, by quadrature:
    zs, wz = np.polynomial.hermite_e.hermegauss(80)
    rates = stats.norm.cdf(0.5 * zs / math.sqrt(1 + OMEGA ** 2))
    seed_var = float(np.sum(wz * (rates - np.sum(wz * rates) / wz.sum()) ** 2) / wz.sum())
    assert c.seed == pytest.approx(seed_var, rel=0.25)
    assert c.mean == pytest.approx(0.5, abs=0.03)
    assert 0 < c.start < 0.25 and 0.1 < c.residual < 0.25
    with pytest.raises(ValueError):
        variance_components(np.ones((10, 1)))


def test_seed_level_power_predicts_the_spread_and_counts_seeds():
    # The half-width formula from pilot components matches the spread of the estimated margin over constructions.
    rng = np.random.default_rng(9)
    w = rng.standard_normal(70)
    pilot = paired_components(_construct(rng, 70, 20, 0.3, 0.4, w), _construct(rng, 70, 20, 0.0, 0.4, w))
    estimates = []
    for _ in range(300):
        a, b = _construct(rng, 70, 4, 0.3, 0.4, w), _construct(rng, 70, 4, 0.0, 0.4, w)
        estimates.append(a.mean() - b.mean())
    predicted = seed_margin_half_width(4, 70, [pilot]) / 1.959963984540054
    assert np.std(estimates) == pytest.approx(predicted, rel=0.3)
    # Hand-made components: Var = (0.01 + 0.01) / S + 0.1 / N + 0.4 / (S N); 5 tasks, N = 70, h = 6 points.
    comp = PairedComponents(0.01, 0.01, 0.1, 0.2, 0.2)
    assert comp.variance(4, 70) == pytest.approx(0.02 / 4 + 0.1 / 70 + 0.4 / 280)
    z = 1.959963984540054
    half = [z * math.sqrt(5 * comp.variance(s, 70)) / 5 for s in (1, 2, 3)]
    assert seed_margin_half_width(2, 70, [comp] * 5) == pytest.approx(half[1])
    need = next(s for s in range(1, 10) if z * math.sqrt(5 * comp.variance(s, 70)) / 5 <= 0.06)
    assert seeds_for_margin(0.06, 70, [comp] * 5) == need
    assert seed_margin_half_width(need - 1, 70, [comp] * 5) > 0.06 if need > 1 else True
    # The start term alone is wider than the target: no number of seeds reaches it.
    assert seeds_for_margin(0.01, 70, [comp] * 5) is None
