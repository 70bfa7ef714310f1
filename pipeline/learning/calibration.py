"""Calibration of the embodiment classifier's logits on held-out chunks, and its reliability curve (issue 31, item 2).

The paper's k* rule (p >= 0.5) assumes a calibrated classifier, and a classifier trained on a few narrow robot demos
is over-confident on robot chunks it did not see. `fit_calibration` maps the decision logit z at step k to
a_k z + b_k:

1. Platt: a_k, b_k by logistic regression of the held-out labels on the held-out logits at that k, robot and human
   chunks weighed equally (the classifier trains on balanced batches, so it estimates the balanced posterior), with
   a small ridge toward the identity (a = 1, b = 0) so a separable k stays finite; a_k >= 0.
2. Robot coverage: where fewer than `coverage` of the held-out robot chunks would pass p >= 0.5 at k (their
   draw-averaged calibrated probability, as k* reads it), b_k is raised by the least amount that lets that share
   pass. At k = 0 this is the rule "held-out robot chunks get k* = 0 in >= coverage of cases"; at every k it makes
   "p_k >= 0.5" a test of "is this chunk as robot-like as all but the (1 - coverage) least robot-like held-out robot
   chunks at this noise level". Under identically distributed embodiments a human chunk passes as often as a robot
   one, so the coverage is the share of both that gets k* = 0 (tested).

Inputs are (N, K, D) decision logits (chunks, diffusion steps, noise draws) and (N,) robot labels.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from scipy.special import expit

from pipeline.errors import DataError

RIDGE = 1e-3  # pull of the Platt fit toward the identity map, against the (weighted-mean) log loss
NEWTON_STEPS = 60
MAX_STEP = 4.0  # largest Newton step in a or b (a separable k would otherwise overshoot)
RELIABILITY_BINS = 10


def _balanced_weights(is_robot: np.ndarray, draws: int) -> np.ndarray:
    """(N * draws,) weights: half the total on robot rows, half on human rows."""
    n_r, n_h = int(is_robot.sum()), int((~is_robot).sum())
    if n_r == 0 or n_h == 0:
        raise DataError("calibration needs held-out chunks of both embodiments", field="embodiment")
    return np.repeat(np.where(is_robot, 0.5 / (n_r * draws), 0.5 / (n_h * draws)), draws)


def _check(logits: np.ndarray, is_robot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    logits, is_robot = np.asarray(logits, np.float64), np.asarray(is_robot, bool)
    if logits.ndim != 3 or logits.shape[0] != is_robot.shape[0]:
        raise ValueError(f"logits must be (N, K, draws) with N = {is_robot.shape[0]}, got {logits.shape}")
    return logits, is_robot


def platt_fit(logits: np.ndarray, is_robot: np.ndarray, *, ridge: float = RIDGE) -> tuple[np.ndarray, np.ndarray]:
    """(a, b), each (K,): the class-balanced logistic regression of the labels on the logits, one per k (Newton's
    method with a backtracking line search, vectorized over k)."""
    logits, is_robot = _check(logits, is_robot)
    n, K, D = logits.shape
    z = logits.transpose(1, 0, 2).reshape(K, n * D)
    y = np.repeat(is_robot.astype(np.float64), D)[None, :]
    w = _balanced_weights(is_robot, D)[None, :]

    def loss(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        s = a[:, None] * z + b[:, None]
        return (w * (np.logaddexp(0.0, s) - y * s)).sum(1) + 0.5 * ridge * ((a - 1.0) ** 2 + b ** 2)

    a, b = np.ones(K), np.zeros(K)
    current = loss(a, b)
    for _ in range(NEWTON_STEPS):
        p = expit(a[:, None] * z + b[:, None])
        r = w * (p - y)
        g_a, g_b = (r * z).sum(1) + ridge * (a - 1.0), r.sum(1) + ridge * b
        h = w * p * (1.0 - p)
        h_aa, h_ab, h_bb = (h * z * z).sum(1) + ridge, (h * z).sum(1), h.sum(1) + ridge
        det = h_aa * h_bb - h_ab ** 2
        da, db = (h_bb * g_a - h_ab * g_b) / det, (h_aa * g_b - h_ab * g_a) / det
        size = np.maximum(np.abs(da), np.abs(db))
        if size.max() < 1e-7:  # converged at every k
            break
        step = np.minimum(1.0, MAX_STEP / np.maximum(size, 1e-12))
        trial = loss(a - step * da, b - step * db)
        for _ in range(30):  # halve the step of each k whose loss rose
            worse = trial > current
            if not worse.any():
                break
            step = np.where(worse, 0.5 * step, step)
            trial = np.where(worse, loss(a - step * da, b - step * db), trial)
        better = trial <= current
        a, b = np.where(better, a - step * da, a), np.where(better, b - step * db, b)
        current = np.where(better, trial, current)
    return np.maximum(a, 0.0), b


def robot_pass_share(logits: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K,) share of the (robot) chunks whose draw-averaged calibrated probability is >= 0.5 at each k."""
    p = expit(a[None, :, None] * logits + b[None, :, None]).mean(-1)
    return (p >= 0.5).mean(0)


def coverage_offset(robot_logits: np.ndarray, a: np.ndarray, b: np.ndarray, coverage: float,
                    iterations: int = 60) -> np.ndarray:
    """(K,) the least delta_k >= 0 such that `coverage` of the robot chunks pass with b_k + delta_k (bisection)."""
    robot_logits = np.asarray(robot_logits, np.float64)
    K = robot_logits.shape[1]
    lo = np.zeros(K)
    need = robot_pass_share(robot_logits, a, b) < coverage
    if not need.any():
        return lo
    s = a[None, :, None] * robot_logits + b[None, :, None]
    hi = np.where(need, np.maximum(0.0, -s.min(axis=(0, 2))) + 1e-6, 0.0)  # every draw of every chunk passes
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        ok = robot_pass_share(robot_logits, a, b + mid) >= coverage
        hi, lo = np.where(need & ok, mid, hi), np.where(need & ~ok, mid, lo)
    return np.where(need, hi + 1e-6, 0.0)


def fit_calibration(logits: np.ndarray, is_robot: np.ndarray, coverage: float) -> dict[str, np.ndarray]:
    """{"a", "b", "platt_b", "offset"} (each (K,)): calibrated logit = a_k z + b_k, b_k = platt_b_k + offset_k."""
    logits, is_robot = _check(logits, is_robot)
    a, platt_b = platt_fit(logits, is_robot)
    offset = coverage_offset(logits[is_robot], a, platt_b, coverage)
    return {"a": a, "b": platt_b + offset, "platt_b": platt_b, "offset": offset}


def apply_calibration(logits, calibration: Optional[dict], k_axis: int = -2):
    """a_k z + b_k along `k_axis` (numpy or torch logits); the logits themselves without a calibration."""
    if calibration is None:
        return logits
    a, b = np.asarray(calibration["a"]), np.asarray(calibration["b"])
    shape = [1] * logits.ndim
    shape[k_axis] = len(a)
    if isinstance(logits, np.ndarray):
        return a.reshape(shape) * logits + b.reshape(shape)
    return (torch.as_tensor(a, dtype=logits.dtype).view(shape) * logits
            + torch.as_tensor(b, dtype=logits.dtype).view(shape))


def paper_kstar(curves: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """min{k : p_k >= threshold} per row of (N, K) curves, K when never (kstar.kstar_from_curves' paper rule)."""
    hit = curves >= threshold
    return np.where(hit.any(axis=1), hit.argmax(axis=1), curves.shape[1]).astype(np.int64)


def kstar_of(logits: np.ndarray, calibration: Optional[dict]) -> np.ndarray:
    """(N,) k* by the paper rule of the draw-averaged (calibrated) probabilities of (N, K, D) logits."""
    return paper_kstar(expit(apply_calibration(np.asarray(logits, np.float64), calibration)).mean(-1))


def reliability(logits: np.ndarray, is_robot: np.ndarray, calibration: Optional[dict],
                bins: int = RELIABILITY_BINS) -> dict:
    """Reliability-curve data of the held-out chunks: per group of k (all k, uncalibrated; with a calibration also
    the Platt map alone over all k, and the whole calibration over all k and each quarter of k), per bin of predicted p (draw-averaged, per chunk and k): the
    predicted mean, the observed share of robot chunks and the number of (chunk, k) pairs. Robot and human chunks
    weigh equally, as in the fit, so a calibrated classifier lies on the diagonal. Empty bins hold None."""
    logits, is_robot = _check(logits, is_robot)
    n, K, _ = logits.shape
    edges = np.linspace(0.0, 1.0, bins + 1)
    w_chunk = _balanced_weights(is_robot, 1)

    def table(p: np.ndarray) -> dict:  # p: (N, k-range)
        flat, label = p.reshape(-1), np.repeat(is_robot, p.shape[1])
        weight = np.repeat(w_chunk, p.shape[1])
        which = np.clip(np.digitize(flat, edges[1:-1]), 0, bins - 1)
        predicted, observed, count = [], [], []
        for i in range(bins):
            sel = which == i
            ws = weight[sel].sum()
            count.append(int(sel.sum()))
            predicted.append(float((weight[sel] * flat[sel]).sum() / ws) if sel.any() else None)
            observed.append(float((weight[sel] * label[sel]).sum() / ws) if sel.any() else None)
        return {"predicted": predicted, "observed": observed, "count": count}

    raw = expit(logits).mean(-1)
    groups = {"uncalibrated, all k": table(raw)}
    if calibration is not None:
        if "platt_b" in calibration:  # the Platt map alone: how well calibrated, before the coverage offset
            platt = {"a": calibration["a"], "b": calibration["platt_b"]}
            groups["Platt only, all k"] = table(expit(apply_calibration(logits, platt)).mean(-1))
        cal = expit(apply_calibration(logits, calibration)).mean(-1)
        groups["calibrated, all k"] = table(cal)
        quarter = max(K // 4, 1)
        for lo in range(0, K, quarter):
            hi = min(lo + quarter, K)
            groups[f"calibrated, k {lo}-{hi - 1}"] = table(cal[:, lo:hi])
    return {"bin_edges": edges.tolist(), "groups": groups, "robot_chunks": int(is_robot.sum()),
            "human_chunks": int((~is_robot).sum())}


def cross_checked_coverage(logits: np.ndarray, is_robot: np.ndarray, fold: np.ndarray, coverage: float) -> dict:
    """The coverage out of sample: for each fold f, the calibration fitted on the other folds' held-out chunks,
    applied to fold f's held-out robot chunks; the share of those with k* = 0, per fold and pooled. (The share on
    the chunks the calibration was fitted on is >= coverage by construction.)"""
    logits, is_robot = _check(logits, is_robot)
    fold = np.asarray(fold)
    per_fold, hits, total = [], 0, 0
    for f in np.unique(fold):
        fit, test = fold != f, (fold == f) & is_robot
        if not test.any() or not (fit & is_robot).any() or not (fit & ~is_robot).any():
            continue
        cal = fit_calibration(logits[fit], is_robot[fit], coverage)
        zero = kstar_of(logits[test], cal) == 0
        per_fold.append(float(zero.mean()))
        hits, total = hits + int(zero.sum()), total + int(zero.size)
    return {"kstar0_share_per_fold": per_fold, "kstar0_share": hits / total if total else None}
