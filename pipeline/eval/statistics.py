"""Paired statistics for comparing methods that share starts and sampling noise.

Every method is rolled out from the same seeded starts, so outcomes pair up by start index. For
two methods A and B on one task:

    mcnemar_exact(a, b)              exact McNemar test: binomial on the discordant pairs
    paired_bootstrap_diff(a, b)      success-rate difference A - B with a paired bootstrap CI
                                     (start indices resampled, the same draw for both methods)
    average_margin({task: (a, b)})   the margin A - B averaged over tasks, with a CI from a
                                     bootstrap over starts within each task
    wilson(k, n)                     Wilson interval of one success rate
    rollouts_for_margin(h, rates)    paired rollouts per task so that the average margin's CI
                                     half-width is <= h, given the discordance rates

Outcomes are arrays of 0/1 (or bool) indexed by start; a 2-D array (starts, training seeds) is
averaged over seeds per start first, so the start stays the unit that is resampled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from scipy import stats

DEFAULT_BOOTSTRAP = 10000


@dataclass(frozen=True)
class McNemarResult:
    a_only: int  # starts where A succeeds and B fails (b in the usual table)
    b_only: int  # starts where B succeeds and A fails (c)
    p_value: float  # two-sided exact


@dataclass(frozen=True)
class Interval:
    estimate: float
    lo: float
    hi: float

    @property
    def half_width(self) -> float:
        return 0.5 * (self.hi - self.lo)

    def excludes_zero(self) -> bool:
        return self.lo > 0.0 or self.hi < 0.0


@dataclass(frozen=True)
class MarginResult:
    margin: Interval  # averaged over tasks
    per_task: dict  # task -> Interval (its own paired bootstrap)


def _per_start(outcomes) -> np.ndarray:
    x = np.asarray(outcomes, dtype=float)
    if x.ndim == 2:
        x = x.mean(axis=1)
    if x.ndim != 1:
        raise ValueError(f"outcomes must be (starts,) or (starts, seeds), got shape {x.shape}")
    if x.size == 0:
        raise ValueError("no outcomes")
    if np.any((x < 0) | (x > 1)) or not np.all(np.isfinite(x)):
        raise ValueError("outcomes must be 0/1 (success) values")
    return x


def _paired(a, b) -> tuple[np.ndarray, np.ndarray]:
    a, b = _per_start(a), _per_start(b)
    if a.shape != b.shape:
        raise ValueError(f"paired outcomes need the same starts: {a.shape} vs {b.shape}")
    return a, b


def mcnemar_exact(a, b) -> McNemarResult:
    """Exact McNemar test on paired binary outcomes (1-D, one rollout per start).

    Under H0 (equal success rates) each discordant pair is A-only or B-only with probability 1/2:
    p = P(|X - n/2| >= |a_only - n/2|), X ~ Binomial(n = a_only + b_only, 1/2); 1 when n = 0.
    """
    a, b = np.asarray(a), np.asarray(b)
    if a.ndim != 1 or a.shape != b.shape:
        raise ValueError("McNemar needs two 1-D outcome arrays over the same starts")
    a, b = a.astype(bool), b.astype(bool)
    n10, n01 = int(np.sum(a & ~b)), int(np.sum(~a & b))
    n = n10 + n01
    p = 1.0 if n == 0 else float(stats.binomtest(min(n10, n01), n, 0.5, alternative="two-sided").pvalue)
    return McNemarResult(n10, n01, min(1.0, p))


def _bootstrap_means(d: np.ndarray, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    idx = rng.integers(0, len(d), size=(int(n_boot), len(d)))
    return d[idx].mean(axis=1)


def _interval(estimate: float, draws: np.ndarray, confidence: float) -> Interval:
    tail = 100 * (1 - confidence) / 2
    lo, hi = np.percentile(draws, [tail, 100 - tail])
    return Interval(float(estimate), float(lo), float(hi))


def paired_bootstrap_diff(a, b, *, n_boot: int = DEFAULT_BOOTSTRAP, seed: int = 0,
                          confidence: float = 0.95) -> Interval:
    """Success rate of A minus B, with a percentile CI from resampling start indices (one draw
    of indices serves both methods, so the pairing is kept)."""
    a, b = _paired(a, b)
    d = a - b
    return _interval(d.mean(), _bootstrap_means(d, n_boot, np.random.default_rng(seed)), confidence)


def average_margin(per_task: Mapping[str, tuple], *, n_boot: int = DEFAULT_BOOTSTRAP, seed: int = 0,
                   confidence: float = 0.95) -> MarginResult:
    """The margin A - B averaged over tasks (each task weighs the same), with a CI: each bootstrap
    replicate resamples starts within every task independently, then averages the tasks' margins."""
    if not per_task:
        raise ValueError("no tasks")
    task_draws, per = [], {}
    for i, (task, (a, b)) in enumerate(sorted(per_task.items())):
        a, b = _paired(a, b)
        d = a - b
        draws = _bootstrap_means(d, n_boot, np.random.default_rng([seed, i]))
        task_draws.append(draws)
        per[task] = _interval(d.mean(), draws, confidence)
    margin = float(np.mean([iv.estimate for iv in per.values()]))
    return MarginResult(_interval(margin, np.mean(task_draws, axis=0), confidence), per)


def best_baseline(success_rates: Mapping[str, Mapping[str, float]], baselines: Sequence[str]) -> str:
    """The baseline with the highest success rate averaged over tasks. success_rates: task -> method -> rate."""
    if not baselines:
        raise ValueError("no baselines")
    tasks = sorted(success_rates)
    return max(baselines, key=lambda m: (np.mean([success_rates[t][m] for t in tasks]), m))


def wilson(successes: int, n: int, confidence: float = 0.95) -> Interval:
    """Wilson score interval of a success rate."""
    if n <= 0:
        return Interval(float("nan"), float("nan"), float("nan"))
    if not 0 <= successes <= n:
        raise ValueError(f"successes {successes} not in [0, {n}]")
    z = float(stats.norm.ppf(0.5 + confidence / 2))
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return Interval(p, max(0.0, centre - half), min(1.0, centre + half))


def paired_difference_variance(a_only_rate: float, b_only_rate: float) -> float:
    """Variance of one paired difference d in {+1, -1, 0} with P(+1) = a_only_rate, P(-1) = b_only_rate."""
    if a_only_rate < 0 or b_only_rate < 0 or a_only_rate + b_only_rate > 1:
        raise ValueError("discordance rates must be >= 0 and sum to <= 1")
    return a_only_rate + b_only_rate - (a_only_rate - b_only_rate) ** 2


def margin_half_width(rollouts: int, discordance: Sequence[tuple[float, float]], confidence: float = 0.95) -> float:
    """Normal-approximation CI half-width of the task-averaged margin with `rollouts` paired
    rollouts per task; discordance: per task (P(A only), P(B only))."""
    if rollouts <= 0:
        raise ValueError("rollouts must be positive")
    z = float(stats.norm.ppf(0.5 + confidence / 2))
    var = sum(paired_difference_variance(p, q) for p, q in discordance)
    return z * math.sqrt(var / rollouts) / len(discordance)


def rollouts_for_margin(target_half_width: float, discordance: Sequence[tuple[float, float]],
                        confidence: float = 0.95) -> int:
    """Smallest paired rollouts per task with margin_half_width <= target_half_width.

    n >= z^2 * sum_t Var(d_t) / (T^2 h^2). Treats the rollouts of a task as independent pairs; a
    training-seed effect (outcomes correlated within a seed) is not reduced by more rollouts,
    so with several seeds per method this is a lower bound: check the bootstrap CI afterwards.
    """
    if target_half_width <= 0:
        raise ValueError("target half-width must be positive")
    if not discordance:
        raise ValueError("no tasks")
    z = float(stats.norm.ppf(0.5 + confidence / 2))
    var = sum(paired_difference_variance(p, q) for p, q in discordance)
    n = z * z * var / (len(discordance) ** 2 * target_half_width ** 2)
    return max(1, int(math.ceil(n - 1e-9)))


def discordance_rates(a, b) -> tuple[float, float]:
    """(P(A only), P(B only)) observed over paired outcomes: the input rollouts_for_margin needs."""
    a, b = _paired(a, b)
    return float(np.mean(a * (1 - b))), float(np.mean(b * (1 - a)))
