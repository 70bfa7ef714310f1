"""Paired statistics for comparing methods that share starts and sampling noise.

Every method is rolled out from the same seeded starts, so outcomes pair up by start index. For
two methods A and B on one task:

    mcnemar_exact(a, b)              exact McNemar test: binomial on the discordant pairs
    paired_bootstrap_diff(a, b)      success-rate difference A - B with a paired bootstrap CI
                                     (start indices resampled, the same draw for both methods)
    average_margin({task: (a, b)})   the margin A - B averaged over tasks, with a CI from a
                                     bootstrap over starts within each task
    wilson(k, n)                     Wilson interval of one success rate (scipy's binomtest)
    rollouts_for_margin(h, rates)    paired rollouts per task so that the average margin's CI
                                     half-width is <= h, given the discordance rates

Outcomes are arrays of 0/1 (or bool) indexed by start; a 2-D array (starts, training seeds) is
averaged over seeds per start first, so the start stays the unit that is resampled.

Seed level (bench v5, issue 30 item 3): the functions above treat the trained networks as fixed. A method's
success rate varies with its training seed too, and with 2 seeds that variance cannot be averaged away. Outcomes
are then (starts, seeds) arrays, seeds of different methods independent trainings, starts shared:

    hierarchical_bootstrap_rate(x)       a method's rate, CI from resampling training seeds, then starts
    hierarchical_bootstrap_diff(a, b)    A - B: each method's seeds resampled on their own, one start draw for
                                         both (the pairing by start is kept)
    hierarchical_average_margin({t: (a, b)})   the same, averaged over tasks (tasks resampled independently)
    seed_permutation_test(a, b)          exact two-sided test of A = B that uses every seed: the networks of
                                         both methods are exchangeable under H0, so every split of the
                                         S_A + S_B seed columns into two groups is equally likely
    seed_permutation_margin_test({...})  the same for the margin averaged over tasks
    mcnemar_all_seeds(a, b)              McNemar over every (seed, start) pair (seed s of A with seed s of B):
                                         a sign flip of each pair, i.e. a test of these trained networks, not
                                         of the methods (it ignores seed variance; see its docstring)
    variance_components(x), paired_components(a, b)   between-seed, between-start and residual variances
    seed_margin_half_width(S, N, comps), seeds_for_margin(h, N, comps)   the power analysis at the seed level
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Mapping, Optional, Sequence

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

    def __iter__(self):  # (estimate, lo, hi): unpacks like the tuple report.wilson returned
        return iter((self.estimate, self.lo, self.hi))

    def __getitem__(self, i: int) -> float:
        return (self.estimate, self.lo, self.hi)[i]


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
    """Wilson score interval of a success rate (scipy.stats.binomtest(k, n).proportion_ci(method="wilson"));
    NaN for n = 0. Unpacks as (rate, lo, hi)."""
    if n <= 0:
        return Interval(float("nan"), float("nan"), float("nan"))
    if not 0 <= successes <= n:
        raise ValueError(f"successes {successes} not in [0, {n}]")
    ci = stats.binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return Interval(successes / n, max(0.0, float(ci.low)), min(1.0, float(ci.high)))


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


# --- seed level ------------------------------------------------------------------------------------------------


def _seed_matrix(outcomes, name: str = "outcomes") -> np.ndarray:
    """(starts, seeds) float array of 0/1 outcomes; a 1-D array is one seed."""
    x = np.asarray(outcomes, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] == 0:
        raise ValueError(f"{name} must be (starts,) or (starts, seeds) with at least one of each, got {x.shape}")
    if not np.all(np.isfinite(x)) or np.any((x < 0) | (x > 1)):
        raise ValueError(f"{name} must be 0/1 (success) values")
    return x


def _start_counts(n_starts: int, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """(n_boot, n_starts) how often each start is drawn in each replicate (n_starts draws with replacement)."""
    return rng.multinomial(n_starts, np.full(n_starts, 1.0 / n_starts), size=int(n_boot)).astype(float)


def _replicate_means(x: np.ndarray, start_counts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The mean of x over the replicate's starts (start_counts) and its own draw of the seed columns."""
    n, s = x.shape
    seed_counts = _start_counts(s, start_counts.shape[0], rng)
    return np.einsum("bj,js,bs->b", start_counts, x, seed_counts) / (n * s)


def _check_paired(a: np.ndarray, b: np.ndarray) -> None:
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"paired outcomes need the same starts: {a.shape[0]} vs {b.shape[0]}")


def hierarchical_bootstrap_rate(outcomes, *, n_boot: int = DEFAULT_BOOTSTRAP, seed: int = 0,
                                confidence: float = 0.95) -> Interval:
    """A method's success rate over (starts, seeds) outcomes, with a percentile CI from a two-level bootstrap: each
    replicate draws the training seeds with replacement and the starts with replacement (the same start draw for
    every seed, since a start is the same start for every network), and averages the drawn cells.

    With one seed the seed level adds nothing (the interval is the starts' alone). With few seeds the seed level's
    bootstrap variance is (S - 1) / S of the sample's, so the interval is somewhat narrow at S = 2-4
    (docs/evaluation.md, "Seed-level statistics", has the coverage measured on constructed outcomes)."""
    x = _seed_matrix(outcomes)
    rng = np.random.default_rng([int(seed), 1])
    draws = _replicate_means(x, _start_counts(x.shape[0], n_boot, rng), rng)
    return _interval(float(x.mean()), draws, confidence)


def _diff_draws(a: np.ndarray, b: np.ndarray, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    starts = _start_counts(a.shape[0], n_boot, rng)
    return _replicate_means(a, starts, rng) - _replicate_means(b, starts, rng)


def hierarchical_bootstrap_diff(a, b, *, n_boot: int = DEFAULT_BOOTSTRAP, seed: int = 0,
                                confidence: float = 0.95) -> Interval:
    """Success rate of A minus B over (starts, seeds) outcomes on the same starts: each replicate draws one set of
    starts for both methods (paired by start) and each method's training seeds on their own (seed s of A and seed
    s of B are independent trainings). The methods may have different numbers of seeds."""
    a, b = _seed_matrix(a, "a"), _seed_matrix(b, "b")
    _check_paired(a, b)
    draws = _diff_draws(a, b, n_boot, np.random.default_rng([int(seed), 2]))
    return _interval(float(a.mean() - b.mean()), draws, confidence)


def hierarchical_average_margin(per_task: Mapping[str, tuple], *, n_boot: int = DEFAULT_BOOTSTRAP, seed: int = 0,
                                confidence: float = 0.95) -> MarginResult:
    """The margin A - B averaged over tasks (each task weighs the same), each task's replicate drawn as in
    `hierarchical_bootstrap_diff`, independently per task (a task's networks are its own trainings)."""
    if not per_task:
        raise ValueError("no tasks")
    draws, per = [], {}
    for i, (task, (a, b)) in enumerate(sorted(per_task.items())):
        a, b = _seed_matrix(a, f"{task} a"), _seed_matrix(b, f"{task} b")
        _check_paired(a, b)
        d = _diff_draws(a, b, n_boot, np.random.default_rng([int(seed), 3, i]))
        draws.append(d)
        per[task] = _interval(float(a.mean() - b.mean()), d, confidence)
    margin = float(np.mean([iv.estimate for iv in per.values()]))
    return MarginResult(_interval(margin, np.mean(draws, axis=0), confidence), per)


@dataclass(frozen=True)
class PermutationResult:
    estimate: float  # the observed statistic (rate or margin of A minus B)
    p_value: float  # two-sided
    permutations: int  # splits counted (all of them when exact)
    exact: bool


def seed_permutation_test(a, b, *, n_perm: int = 20000, seed: int = 0, exact_limit: int = 200000
                          ) -> PermutationResult:
    """Exact two-sided test of "A and B have the same success rate" that uses every seed of both methods.

    a: (starts, S_A), b: (starts, S_B) on the same starts. Under H0 the S_A + S_B trained networks are exchangeable
    (independent trainings of one distribution), so the method labels may be permuted among the seed columns: the
    statistic (mean of A's columns minus mean of B's) is compared with its value under every split of the columns
    into S_A and S_B (C(S_A + S_B, S_A) splits: 70 at 4 + 4 seeds, so p >= 2/70 = 0.029). Starts stay paired inside
    each column. Seed variance is part of the null distribution, unlike McNemar on fixed networks."""
    return seed_permutation_margin_test({"task": (a, b)}, n_perm=n_perm, seed=seed, exact_limit=exact_limit)


def _column_split_stats(cols: np.ndarray, n_a: int) -> np.ndarray:
    """The A-minus-B statistic for every split of the column means `cols` into n_a (A) and the rest (B)."""
    total, n = float(cols.sum()), len(cols)
    out = []
    for group in itertools.combinations(range(n), n_a):
        sa = float(cols[list(group)].sum())
        out.append(sa / n_a - (total - sa) / (n - n_a))
    return np.array(out)


def seed_permutation_margin_test(per_task: Mapping[str, tuple], *, n_perm: int = 20000, seed: int = 0,
                                 exact_limit: int = 200000) -> PermutationResult:
    """`seed_permutation_test` for the margin A - B averaged over tasks: the seed columns are permuted within each
    task (independently across tasks). Exact when the product of the tasks' split counts is <= exact_limit, else
    n_perm random splits per task (p = (1 + hits) / (1 + n_perm))."""
    if not per_task:
        raise ValueError("no tasks")
    split_stats, observed = [], []
    for task, (a, b) in sorted(per_task.items()):
        a, b = _seed_matrix(a, f"{task} a"), _seed_matrix(b, f"{task} b")
        _check_paired(a, b)
        if math.comb(a.shape[1] + b.shape[1], a.shape[1]) > exact_limit:
            raise ValueError(f"{task}: too many seed splits to enumerate")
        cols = np.concatenate([a.mean(axis=0), b.mean(axis=0)])
        split_stats.append(_column_split_stats(cols, a.shape[1]))
        observed.append(float(a.mean(axis=0).mean() - b.mean(axis=0).mean()))
    t_obs = float(np.mean(observed))
    tol = 1e-12
    sizes = [len(v) for v in split_stats]
    if math.prod(sizes) <= exact_limit:
        grid = np.zeros(1)
        for v in split_stats:  # every combination of one split per task, averaged over tasks
            grid = (grid[:, None] + v[None, :]).reshape(-1)
        stats_all = grid / len(split_stats)
        p = float(np.mean(np.abs(stats_all) >= abs(t_obs) - tol))
        return PermutationResult(t_obs, min(1.0, p), int(len(stats_all)), True)
    rng = np.random.default_rng([int(seed), 4])
    total = np.zeros(int(n_perm))
    for v in split_stats:
        total += v[rng.integers(0, len(v), size=int(n_perm))]
    hits = int(np.sum(np.abs(total / len(split_stats)) >= abs(t_obs) - tol))
    return PermutationResult(t_obs, min(1.0, (1 + hits) / (1 + int(n_perm))), int(n_perm), False)


def mcnemar_all_seeds(a, b) -> McNemarResult:
    """Exact McNemar over every (seed, start) pair: seed s of A paired with seed s of B on each start, over the
    seeds both have; the discordant pairs of all seeds pooled (a sign flip of each pair's difference: the exact
    permutation test over (seed, start) pairs, stratified by both).

    It holds the trained networks fixed: it asks whether these networks differ on these starts, and its p-value
    ignores how much a network changes with its training seed (with seed variance it rejects a true method-level
    null far more often than its level; tests/test_eval_statistics_seeds.py). For a claim about the methods use
    `seed_permutation_test` or the hierarchical bootstrap."""
    a, b = _seed_matrix(a, "a"), _seed_matrix(b, "b")
    _check_paired(a, b)
    k = min(a.shape[1], b.shape[1])
    a, b = a[:, :k].astype(bool), b[:, :k].astype(bool)
    n10, n01 = int(np.sum(a & ~b)), int(np.sum(~a & b))
    n = n10 + n01
    p = 1.0 if n == 0 else float(stats.binomtest(min(n10, n01), n, 0.5, alternative="two-sided").pvalue)
    return McNemarResult(n10, n01, min(1.0, p))


@dataclass(frozen=True)
class VarianceComponents:
    """One method on one task, outcomes (starts, seeds): x_js = mean + seed_s + start_j + residual_js."""

    mean: float
    seed: float  # between-seed variance of the rate (a network's own success rate across training seeds)
    start: float  # between-start variance (how much easier one start is than another)
    residual: float  # what is left per (seed, start) cell
    starts: int
    seeds: int


def variance_components(outcomes) -> VarianceComponents:
    """Method-of-moments (two-way random-effects ANOVA, one observation per cell) variance components of
    (starts, seeds) outcomes; negative estimates are set to 0. Needs >= 2 seeds and >= 2 starts."""
    x = _seed_matrix(outcomes)
    n, s = x.shape
    if n < 2 or s < 2:
        raise ValueError(f"variance components need >= 2 starts and >= 2 seeds, got {n} x {s}")
    grand = float(x.mean())
    seed_means, start_means = x.mean(axis=0), x.mean(axis=1)
    ms_seed = n * float(np.sum((seed_means - grand) ** 2)) / (s - 1)
    ms_start = s * float(np.sum((start_means - grand) ** 2)) / (n - 1)
    resid = x - start_means[:, None] - seed_means[None, :] + grand
    ms_res = float(np.sum(resid ** 2)) / ((n - 1) * (s - 1))
    return VarianceComponents(grand, max(0.0, (ms_seed - ms_res) / n), max(0.0, (ms_start - ms_res) / s), ms_res,
                              n, s)


@dataclass(frozen=True)
class PairedComponents:
    """What the variance of a paired difference A - B is made of, per task (see `seed_margin_half_width`)."""

    seed_a: float
    seed_b: float
    start_diff: float  # between-start variance of the difference of the start effects (shared starts)
    residual_a: float
    residual_b: float

    def variance(self, seeds: int, rollouts: int, seeds_b: Optional[int] = None) -> float:
        """Variance of the estimated difference with `seeds` networks of A (seeds_b of B; default the same) on
        `rollouts` shared starts."""
        sa, sb, n = int(seeds), int(seeds if seeds_b is None else seeds_b), int(rollouts)
        if sa < 1 or sb < 1 or n < 1:
            raise ValueError("seeds and rollouts must be positive")
        return (self.seed_a / sa + self.seed_b / sb + self.start_diff / n
                + self.residual_a / (sa * n) + self.residual_b / (sb * n))


def paired_components(a, b) -> PairedComponents:
    """Variance components of a paired difference from pilot outcomes a (starts, S_A), b (starts, S_B), S >= 2.

    The start term: the sample variance over starts of D_j = mean_s a_js - mean_s b_js has expectation
    start_diff + residual_a / S_A + residual_b / S_B."""
    a, b = _seed_matrix(a, "a"), _seed_matrix(b, "b")
    _check_paired(a, b)
    ca, cb = variance_components(a), variance_components(b)
    d = a.mean(axis=1) - b.mean(axis=1)
    start_diff = float(np.var(d, ddof=1)) - ca.residual / a.shape[1] - cb.residual / b.shape[1]
    return PairedComponents(ca.seed, cb.seed, max(0.0, start_diff), ca.residual, cb.residual)


def seed_margin_half_width(seeds: int, rollouts: int, components: Sequence[PairedComponents],
                           confidence: float = 0.95) -> float:
    """Normal-approximation CI half-width of the task-averaged margin with `seeds` training seeds per method and
    `rollouts` paired starts per task: z * sqrt(sum_t Var_t) / T, Var_t = (seed_a + seed_b) / S + start_diff / N
    + (residual_a + residual_b) / (S N). More rollouts shrink only the start and residual terms: the seed term
    needs seeds."""
    if not components:
        raise ValueError("no tasks")
    z = float(stats.norm.ppf(0.5 + confidence / 2))
    return z * math.sqrt(sum(c.variance(seeds, rollouts) for c in components)) / len(components)


def seeds_for_margin(target_half_width: float, rollouts: int, components: Sequence[PairedComponents],
                     confidence: float = 0.95, max_seeds: int = 64) -> Optional[int]:
    """Smallest number of training seeds per method with seed_margin_half_width <= target at `rollouts` starts
    per task; None when even max_seeds seeds do not reach it (the start term alone may already be wider)."""
    if target_half_width <= 0:
        raise ValueError("target half-width must be positive")
    for s in range(1, int(max_seeds) + 1):
        if seed_margin_half_width(s, rollouts, components, confidence) <= target_half_width:
            return s
    return None


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """P(score of a positive > score of a negative), ties count half (Mann-Whitney)."""
    scores, labels = np.asarray(scores, float), np.asarray(labels, bool)
    pos, neg = scores[labels], scores[~labels]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    diff = pos[:, None] - neg[None, :]
    return float((diff > 0).mean() + 0.5 * (diff == 0).mean())


def auroc_interval(scores: np.ndarray, labels: np.ndarray, *, n_boot: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Percentile 95 % CI of `auroc` from resampling the items (demos) with replacement."""
    scores, labels = np.asarray(scores, float), np.asarray(labels, bool)
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(n_boot):
        idx = rng.integers(0, len(scores), len(scores))
        if labels[idx].all() or not labels[idx].any():
            continue
        draws.append(auroc(scores[idx], labels[idx]))
    if not draws:
        return float("nan"), float("nan")
    lo, hi = np.percentile(draws, [2.5, 97.5])
    return float(lo), float(hi)
