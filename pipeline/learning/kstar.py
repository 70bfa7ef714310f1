"""k* annotation: p(robot) for every human chunk at every k, batched over k, chunks and draws.

For a block of C chunks the classifier sees one tensor of C x K x draws noised chunks (formed by
`noise_chunks`), so there is no Python loop over k. Curves are averaged over draws, optionally
smoothed along k with an EMA, and turned into k* by the paper's rule or a monotone variant.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import numpy as np
import pandas as pd
import torch
from scipy.signal import lfilter

from pipeline.errors import DataError
from pipeline.io import atomic
from pipeline.learning.calibration import apply_calibration
from pipeline.learning.classifier import (ClassifierResult, fold_grid_logit_blocks, grid_logit_blocks,  # noqa: F401
                                          per_k_accuracy)
from pipeline.learning.learning_config import KStarConfig, to_dict
from pipeline.learning.data import ChunkSet
from pipeline.learning.noise import make_train_scheduler, noise_chunks


def fold_probability_curves(result: ClassifierResult, chunks: ChunkSet, *, num_draws: int = 4, seed: int = 0,
                            chunks_per_batch: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """(decision curves (F, N, K), raw curves (F, N, K)): each fold's p averaged over draws, all folds on the same
    noise draws. decision = sigmoid of the calibrated (ClassifierConfig.calibrate) z - z_ref(s); raw = sigmoid(z)."""
    n, K, F = len(chunks), result.diffusion.num_train_timesteps, len(result.models)
    decision, raw = np.empty((F, n, K), np.float32), np.empty((F, n, K), np.float32)
    for sl, logits, z_ref in fold_grid_logit_blocks(result, chunks, num_draws, seed, chunks_per_batch):
        raw[:, sl] = torch.sigmoid(logits).mean(-1).numpy()
        calibrated = apply_calibration(logits - z_ref[:, :, None, None], result.calibration)
        decision[:, sl] = torch.sigmoid(calibrated).mean(-1).numpy()
    return decision, raw


def probability_curves(result: ClassifierResult, chunks: ChunkSet, *, num_draws: int = 4, seed: int = 0,
                       chunks_per_batch: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """(decision curves, raw curves), each (N, K): p averaged over draws and over the folds' classifiers.

    raw = sigmoid(z(k, A^k, s)); decision = sigmoid(z - z_ref(s)) (equal to raw unless the variant
    is state_prior_removed), calibrated per k when the classifier was (ClassifierConfig.calibrate).
    """
    decision, raw = fold_probability_curves(result, chunks, num_draws=num_draws, seed=seed,
                                            chunks_per_batch=chunks_per_batch)
    return decision.mean(0), raw.mean(0)


def ema_along_k(curves: np.ndarray, alpha: float) -> np.ndarray:
    """s[0] = p[0]; s[k] = alpha * s[k-1] + (1 - alpha) * p[k]. Vectorized over chunks."""
    if alpha <= 0.0:
        return curves

    zi = (alpha * curves[:, :1]).astype(np.float64)
    out, _ = lfilter([1.0 - alpha], [1.0, -alpha], curves.astype(np.float64), axis=1, zi=zi)
    return out.astype(curves.dtype)


def kstar_from_curves(curves: np.ndarray, *, threshold: float = 0.5, rule: str = "paper",
                      monotone_eps: float = 0.05) -> np.ndarray:
    """k* per row of an (N, K) curve; K when the condition never holds (the chunk is never used).

    paper: k* = min{k : p_k >= threshold}.
    monotone: k* = min{k : p_j >= threshold - eps for every j >= k}.
    """
    n, K = curves.shape
    if rule == "paper":
        hit = curves >= threshold
    elif rule == "monotone":
        ok = curves >= threshold - monotone_eps
        hit = np.flip(np.logical_and.accumulate(np.flip(ok, axis=1), axis=1), axis=1)
    else:
        raise ValueError(f"unknown k* rule {rule!r}")
    return np.where(hit.any(axis=1), hit.argmax(axis=1), K).astype(np.int64)


def usable_fraction(kstar: np.ndarray, num_train_timesteps: int) -> np.ndarray:
    """Fraction of human chunks usable at each k (k >= k*): the paper's Fig. "linegraph", left."""
    k = np.arange(num_train_timesteps)
    if len(kstar) == 0:
        return np.zeros(num_train_timesteps)
    return (np.asarray(kstar)[None, :] <= k[:, None]).mean(axis=1)


@dataclass
class KStarResult:
    demo: np.ndarray  # (N,) human demo ids
    frame: np.ndarray  # (N,) current frame of each chunk
    kstar: np.ndarray  # (N,) int in [0, K]
    curves: np.ndarray  # (N, K) decision probabilities after smoothing
    raw_curves: np.ndarray  # (N, K) sigmoid of the classifier's own logit, before prior removal / smoothing
    usable_fraction: np.ndarray  # (K,)
    config: KStarConfig
    variant: str
    # Cross-fitted classifiers: per chunk, the spread (std) over the folds of the k* each fold's own curve gives, and
    # the usable fraction per fold (F, K). None with one classifier.
    fold_kstar_std: Optional[np.ndarray] = None
    fold_usable_fraction: Optional[np.ndarray] = None

    @property
    def num_train_timesteps(self) -> int:
        return int(self.curves.shape[1])

    def kstar_for(self, chunks: ChunkSet) -> np.ndarray:
        """k* aligned with `chunks` (for train_policy): robot chunks get 0, human chunks their k*."""
        lookup = {(d, int(f)): int(k) for d, f, k in zip(self.demo, self.frame, self.kstar)}
        out = np.zeros(len(chunks), np.int64)
        robot = chunks.is_robot.numpy()
        for i in np.nonzero(~robot)[0]:
            key = (chunks.demo[i], int(chunks.frame[i]))
            if key not in lookup:
                raise DataError(f"no k* for the chunk at frame {key[1]}", demo=str(key[0]), field="kstar")
            out[i] = lookup[key]
        return out

    def to_frame(self) -> pd.DataFrame:
        """demo, frame, kstar and the full curve as p_000 ... p_{K-1}."""
        table = pd.DataFrame({"demo": self.demo.astype(str), "frame": self.frame, "kstar": self.kstar})
        if self.fold_kstar_std is not None:
            table["kstar_fold_std"] = self.fold_kstar_std
        curves = pd.DataFrame(self.curves, columns=[f"p_{k:03d}" for k in range(self.num_train_timesteps)])
        return pd.concat([table, curves], axis=1)

    @classmethod
    def from_frame(cls, frame: pd.DataFrame, variant: str = "", config: Optional[KStarConfig] = None) -> "KStarResult":
        """Inverse of to_frame (the stored kstar_annotations table)."""
        for col in ("demo", "frame", "kstar"):
            if col not in frame.columns:
                raise DataError("k* table column is missing", field=col)
        curve_cols = sorted(c for c in frame.columns if c.startswith("p_"))
        curves = frame[curve_cols].to_numpy(float)
        kstar = frame["kstar"].to_numpy(np.int64)
        spread = frame["kstar_fold_std"].to_numpy(float) if "kstar_fold_std" in frame.columns else None
        return cls(frame["demo"].to_numpy(dtype=object), frame["frame"].to_numpy(np.int64), kstar, curves, curves,
                   usable_fraction(kstar, len(curve_cols)), config or KStarConfig(), variant, spread)

    def save(self, path) -> Path:
        """Parquet with one row per human chunk plus <path>.json with the usable fraction and config."""
        path = Path(path)
        atomic.write_parquet(path, self.to_frame())
        atomic.write_json(path.with_suffix(path.suffix + ".json"),
                          {"variant": self.variant, "config": to_dict(self.config),
                           "usable_fraction": self.usable_fraction,
                           **({"fold_usable_fraction": self.fold_usable_fraction}
                              if self.fold_usable_fraction is not None else {})})
        return path


def annotate_kstar(result: ClassifierResult, chunks: ChunkSet, cfg: Optional[KStarConfig] = None) -> KStarResult:
    """k* for every human chunk of `chunks` (robot chunks are skipped): the rule on the folds' mean curve, and with
    several folds the spread of the folds' own k*."""
    cfg = cfg or KStarConfig()
    cfg.validate()
    human = chunks.human()
    K = result.diffusion.num_train_timesteps
    fold_decision, fold_raw = fold_probability_curves(result, human, num_draws=cfg.num_draws, seed=cfg.seed,
                                                      chunks_per_batch=cfg.chunks_per_batch)
    decision, raw = fold_decision.mean(0), fold_raw.mean(0)

    def rule(curves: np.ndarray) -> np.ndarray:
        return kstar_from_curves(ema_along_k(curves, cfg.ema_alpha), threshold=cfg.threshold, rule=cfg.rule,
                                 monotone_eps=cfg.monotone_eps)

    curves = ema_along_k(decision, cfg.ema_alpha)
    ks = kstar_from_curves(curves, threshold=cfg.threshold, rule=cfg.rule, monotone_eps=cfg.monotone_eps)
    spread = fold_usable = None
    if len(fold_decision) > 1:
        per_fold = np.stack([rule(c) for c in fold_decision])  # (F, N)
        spread = per_fold.std(axis=0)
        fold_usable = np.stack([usable_fraction(k, K) for k in per_fold])
    return KStarResult(human.demo.copy(), human.frame.copy(), ks, curves, raw, usable_fraction(ks, K), cfg,
                       result.config.variant, spread, fold_usable)
