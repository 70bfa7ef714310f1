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

from pipeline.errors import DataError
from pipeline.io import atomic
from pipeline.learning.classifier import PRIOR_DRAWS, ClassifierResult
from pipeline.learning.config import KStarConfig, to_dict
from pipeline.learning.data import ChunkSet
from pipeline.learning.noise import make_train_scheduler, noise_chunks


def _grid_logits(result: ClassifierResult, chunks: ChunkSet, num_draws: int, seed: int, chunks_per_batch: int
                 ) -> Iterator[tuple[slice, torch.Tensor, torch.Tensor]]:
    """Yield (chunk slice, logits (C, K, draws), reference logit z_ref (C,)) block by block.

    z_ref is 0 except for the state_prior_removed variant.
    """
    model, K = result.model, result.diffusion.num_train_timesteps
    scheduler = make_train_scheduler(result.diffusion)
    generator = torch.Generator().manual_seed(seed)
    obs_all = result.normalizer.normalize_obs(chunks.obs)
    act_all = result.normalizer.action.normalize(chunks.actions)
    k_values = torch.arange(K)
    horizon, adim = chunks.horizon, chunks.action_dim
    with torch.inference_mode():
        for start in range(0, len(chunks), chunks_per_batch):
            sl = slice(start, min(start + chunks_per_batch, len(chunks)))
            clean, obs = act_all[sl], obs_all[sl]
            c = clean.shape[0]
            rows = clean[:, None, None].expand(c, K, num_draws, horizon, adim).reshape(-1, horizon, adim)
            ks = k_values[None, :, None].expand(c, K, num_draws).reshape(-1)
            noise = torch.randn(rows.shape, generator=generator)
            noisy = noise_chunks(scheduler, rows, ks, noise).view(c, K, num_draws, horizon, adim)
            logits = model.grid_logits(noisy, k_values, obs)
            z_ref = torch.zeros(c)
            if model.variant == "state_prior_removed":
                if model.prior_reference == "state_only":
                    z_ref = model.state_only_logit(obs)
                else:  # own logit on (almost) pure noise at k = K-1
                    prior_rows = clean[:, None].expand(c, PRIOR_DRAWS, horizon, adim).reshape(-1, horizon, adim)
                    prior_k = torch.full((prior_rows.shape[0],), K - 1, dtype=torch.long)
                    prior_noisy = noise_chunks(scheduler, prior_rows, prior_k,
                                               torch.randn(prior_rows.shape, generator=generator))
                    z_ref = model.grid_logits(prior_noisy.view(c, 1, PRIOR_DRAWS, horizon, adim),
                                              k_values[-1:], obs).mean(dim=(1, 2))
            yield sl, logits, z_ref


def probability_curves(result: ClassifierResult, chunks: ChunkSet, *, num_draws: int = 4, seed: int = 0,
                       chunks_per_batch: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """(decision curves, raw curves), each (N, K): p averaged over draws.

    raw = sigmoid(z(k, A^k, s)); decision = sigmoid(z - z_ref(s)) (equal to raw unless the variant
    is state_prior_removed).
    """
    n, K = len(chunks), result.diffusion.num_train_timesteps
    decision, raw = np.empty((n, K), np.float32), np.empty((n, K), np.float32)
    for sl, logits, z_ref in _grid_logits(result, chunks, num_draws, seed, chunks_per_batch):
        raw[sl] = torch.sigmoid(logits).mean(-1).numpy()
        decision[sl] = torch.sigmoid(logits - z_ref[:, None, None]).mean(-1).numpy()
    return decision, raw


def ema_along_k(curves: np.ndarray, alpha: float) -> np.ndarray:
    """s[0] = p[0]; s[k] = alpha * s[k-1] + (1 - alpha) * p[k]. Vectorized over chunks."""
    if alpha <= 0.0:
        return curves
    from scipy.signal import lfilter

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
        curves = pd.DataFrame(self.curves, columns=[f"p_{k:03d}" for k in range(self.num_train_timesteps)])
        return pd.concat([table, curves], axis=1)

    def save(self, path) -> Path:
        """Parquet with one row per human chunk plus <path>.json with the usable fraction and config."""
        path = Path(path)
        atomic.write_parquet(path, self.to_frame())
        atomic.write_json(path.with_suffix(path.suffix + ".json"),
                          {"variant": self.variant, "config": to_dict(self.config),
                           "usable_fraction": self.usable_fraction})
        return path


def annotate_kstar(result: ClassifierResult, chunks: ChunkSet, cfg: Optional[KStarConfig] = None) -> KStarResult:
    """k* for every human chunk of `chunks` (robot chunks are skipped)."""
    cfg = cfg or KStarConfig()
    cfg.validate()
    human = chunks.human()
    K = result.diffusion.num_train_timesteps
    decision, raw = probability_curves(result, human, num_draws=cfg.num_draws, seed=cfg.seed,
                                       chunks_per_batch=cfg.chunks_per_batch)
    curves = ema_along_k(decision, cfg.ema_alpha)
    ks = kstar_from_curves(curves, threshold=cfg.threshold, rule=cfg.rule, monotone_eps=cfg.monotone_eps)
    return KStarResult(human.demo.copy(), human.frame.copy(), ks, curves, raw, usable_fraction(ks, K), cfg,
                       result.config.variant)


def per_k_accuracy(result: ClassifierResult, chunks: ChunkSet, *, num_draws: int = 2, seed: int = 1,
                   chunks_per_batch: int = 32) -> dict[str, np.ndarray]:
    """Held-out accuracy at each k (per draw, threshold 0.5), balanced over embodiments.

    Keys: k, robot, human, balanced (the classifier's own logit) and, for state_prior_removed,
    balanced_prior_removed (the decision logit z - z_ref).
    """
    K = result.diffusion.num_train_timesteps
    is_robot = chunks.is_robot
    correct = {name: torch.zeros(K) for name in ("robot", "human", "robot_adj", "human_adj")}
    for sl, logits, z_ref in _grid_logits(result, chunks, num_draws, seed, chunks_per_batch):
        label = is_robot[sl][:, None, None]
        for suffix, z in (("", logits), ("_adj", logits - z_ref[:, None, None])):
            right = (z >= 0) == label  # (C, K, D)
            correct["robot" + suffix] += (right & label).float().mean(-1).sum(0)
            correct["human" + suffix] += (right & ~label).float().mean(-1).sum(0)
    n_robot, n_human = int(is_robot.sum()), int((~is_robot).sum())
    if n_robot == 0 or n_human == 0:
        raise DataError("per-k accuracy needs held-out chunks of both embodiments", field="embodiment")
    out = {"k": np.arange(K)}
    for suffix in ("", "_adj"):
        robot_acc = (correct["robot" + suffix] / n_robot).numpy()
        human_acc = (correct["human" + suffix] / n_human).numpy()
        if suffix == "":
            out["robot"], out["human"] = robot_acc, human_acc
            out["balanced"] = 0.5 * (robot_acc + human_acc)
        elif result.config.variant == "state_prior_removed":
            out["balanced_prior_removed"] = 0.5 * (robot_acc + human_acc)
    return out
