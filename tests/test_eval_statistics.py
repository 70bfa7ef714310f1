"""Paired statistics on constructed outcomes with known answers."""

import math

import numpy as np
import pytest

from pipeline.eval.statistics import (average_margin, best_baseline, discordance_rates, margin_half_width,
                                      mcnemar_exact, paired_bootstrap_diff, paired_difference_variance,
                                      rollouts_for_margin, wilson)


def _pairs(n11, n10, n01, n00):
    a = np.array([1] * n11 + [1] * n10 + [0] * n01 + [0] * n00, bool)
    b = np.array([1] * n11 + [0] * n10 + [1] * n01 + [0] * n00, bool)
    return a, b


def test_mcnemar_exact_known_values():
    r = mcnemar_exact(*_pairs(10, 0, 6, 4))
    assert (r.a_only, r.b_only) == (0, 6) and math.isclose(r.p_value, 2 * 0.5 ** 6)  # 0.03125
    assert math.isclose(mcnemar_exact(*_pairs(3, 6, 0, 1)).p_value, 0.03125)  # symmetric in A and B
    # b=2, c=8: 2 * P(X <= 2), X ~ Bin(10, 1/2) = 2 * (1 + 10 + 45) / 1024
    assert math.isclose(mcnemar_exact(*_pairs(0, 2, 8, 0)).p_value, 112 / 1024)
    assert mcnemar_exact(*_pairs(5, 3, 3, 5)).p_value == 1.0  # balanced discordance
    assert mcnemar_exact(*_pairs(5, 0, 0, 5)).p_value == 1.0  # no discordant pair
    with pytest.raises(ValueError):
        mcnemar_exact([1, 0], [1, 0, 1])


def test_paired_bootstrap_identical_and_dominant():
    rng = np.random.default_rng(0)
    a = rng.random(40) < 0.4
    same = paired_bootstrap_diff(a, a.copy())
    assert (same.estimate, same.lo, same.hi) == (0.0, 0.0, 0.0)
    full = paired_bootstrap_diff(np.ones(30), np.zeros(30))
    assert (full.estimate, full.lo, full.hi) == (1.0, 1.0, 1.0)


def test_paired_bootstrap_is_seeded_paired_and_antisymmetric():
    a, b = _pairs(20, 12, 4, 14)  # diff = 8/50 = 0.16
    r = paired_bootstrap_diff(a, b, seed=3)
    assert math.isclose(r.estimate, 0.16) and r.lo < 0.16 < r.hi
    assert r == paired_bootstrap_diff(a, b, seed=3)
    flipped = paired_bootstrap_diff(b, a, seed=3)
    assert math.isclose(flipped.estimate, -0.16) and math.isclose(flipped.lo, -r.hi) and math.isclose(flipped.hi, -r.lo)
    # Pairing: the SE is that of the discordant differences, sqrt(Var(d)/n), narrower than unpaired.
    se = math.sqrt(paired_difference_variance(12 / 50, 4 / 50) / 50)
    assert abs(r.half_width - 1.96 * se) < 0.25 * 1.96 * se
    unpaired = 1.96 * math.sqrt(a.mean() * (1 - a.mean()) / 50 + b.mean() * (1 - b.mean()) / 50)
    assert r.half_width < unpaired


def test_seed_axis_is_averaged_per_start():
    a = np.array([[1, 1], [1, 0], [0, 0]])  # (starts, seeds)
    b = np.array([[1, 0], [0, 0], [0, 0]])
    r = paired_bootstrap_diff(a, b)
    assert math.isclose(r.estimate, (0.5 + 0.5 + 0.0) / 3)


def test_average_margin_over_tasks():
    up = (np.ones(20), np.zeros(20))  # +1 on every start
    tie = _pairs(8, 0, 0, 12)  # 0 on every start
    m = average_margin({"a": up, "b": tie})
    assert (m.margin.estimate, m.margin.lo, m.margin.hi) == (0.5, 0.5, 0.5)
    assert m.per_task["a"].estimate == 1.0 and m.per_task["b"].estimate == 0.0
    noisy = average_margin({"a": _pairs(5, 9, 3, 3), "b": _pairs(2, 6, 2, 10)}, seed=1)
    assert math.isclose(noisy.margin.estimate, 0.5 * (6 / 20 + 4 / 20))
    assert noisy.margin.lo < noisy.margin.estimate < noisy.margin.hi
    # Averaging two independent tasks narrows the CI below either task's own.
    assert noisy.margin.half_width < min(iv.half_width for iv in noisy.per_task.values())


def test_wilson_known_values():
    r = wilson(5, 10)
    assert r.estimate == 0.5 and math.isclose(r.lo, 0.2366, abs_tol=1e-4) and math.isclose(r.hi, 0.7634, abs_tol=1e-4)
    assert wilson(0, 4).lo == 0.0 and wilson(4, 4).hi == 1.0
    assert math.isnan(wilson(0, 0).estimate)


def test_best_baseline_by_average_rate():
    rates = {"t1": {"naive": 0.3, "robot_only": 0.5}, "t2": {"naive": 0.4, "robot_only": 0.1}}
    assert best_baseline(rates, ["naive", "robot_only"]) == "naive"


def test_rollouts_for_margin_formula_and_coverage():
    disc = [(0.2, 0.05)] * 5
    # n = z^2 * sum Var / (T^2 h^2) = 1.96^2 * 5 * (0.25 - 0.15^2) / (25 * 0.06^2) = 48.6 -> 49
    n = rollouts_for_margin(0.06, disc)
    assert n == 49
    assert margin_half_width(n, disc) <= 0.06 < margin_half_width(n - 1, disc)
    # The bootstrap CI of simulated outcomes at that n has about the target half-width.
    rng = np.random.default_rng(0)
    widths = []
    for rep in range(20):
        per_task = {}
        for t in range(5):
            u = rng.random(n)
            a = (u < 0.2) | (u > 0.7)  # A only: u < 0.2; B only: 0.2 <= u < 0.25; both: u > 0.7
            b = ((u >= 0.2) & (u < 0.25)) | (u > 0.7)
            per_task[f"t{t}"] = (a, b)
        widths.append(average_margin(per_task, n_boot=2000, seed=rep).margin.half_width)
    assert abs(np.mean(widths) - 0.06) < 0.01
    assert discordance_rates(*_pairs(1, 3, 1, 5)) == (0.3, 0.1)
    with pytest.raises(ValueError):
        rollouts_for_margin(0.06, [(0.7, 0.5)])
