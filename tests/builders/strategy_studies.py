"""Synthetic two-strategy studies behind the tests, the CLI and docs/learning.md.

`kstar_study`: train the classifier, annotate k*, report AUROC(k* of B chunks vs A-like chunks).
`objective_study`: train methods on the same set and measure how close their sampled first
chunks are to strategy A (the robot's) versus strategy B, from states in the robot's start region.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import numpy as np
import pandas as pd
import torch

from pipeline.learning.classifier import train_classifier
from pipeline.learning.learning_config import ClassifierConfig, KStarConfig, TrainConfig
from pipeline.learning.learning_config import ChunkConfig
from pipeline.learning.data import ChunkSet, build_chunks
from pipeline.learning.kstar import KStarResult, annotate_kstar
from pipeline.learning.metrics import auroc
from pipeline.learning.normalizer import LimitsNormalizer
from builders.synthetic_strategies import SyntheticSpec, make_two_strategy_frame, strategy_path
from pipeline.learning.training import train_policy
from pipeline.schema import EE_POS, EE_ROTVEC, GRIPPER


def kstar_study(chunks: ChunkSet, strategy_of: dict[str, str], classifier_cfg: ClassifierConfig,
                kstar_cfg: Optional[KStarConfig] = None) -> dict:
    clf = train_classifier(chunks, classifier_cfg)
    ks = annotate_kstar(clf, chunks, kstar_cfg or KStarConfig())
    return {"classifier": clf, "kstar": ks, **kstar_summary(ks, strategy_of)}


def kstar_summary(ks: KStarResult, strategy_of: dict[str, str]) -> dict:
    label = np.array([strategy_of[d] for d in ks.demo])
    a_like, b = ks.kstar[label == "A_like"], ks.kstar[label == "B"]
    K = ks.num_train_timesteps
    return {"auroc": auroc(b, a_like), "median_kstar_a_like": float(np.median(a_like)),
            "median_kstar_b": float(np.median(b)), "never_used_a_like": float((a_like >= K).mean()),
            "never_used_b": float((b >= K).mean())}


def reference_first_chunks(spec: SyntheticSpec, cfg_chunk, n: int, seed: int) -> tuple[ChunkSet, ChunkSet]:
    """Noise-free first chunks of strategy A and B from the same n robot-region starts and goals."""
    rng = np.random.default_rng(seed)
    nominal_start, nominal_goal = np.array([0.45, 0.0, 0.30]), np.array([0.55, 0.10, 0.05])
    tables = {"A": [], "B": []}
    for i in range(n):
        half = spec.robot_start_halfwidth
        start = nominal_start + np.array([rng.uniform(-half, half), rng.uniform(-half, half), 0.0])
        goal = nominal_goal + np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), 0.0])
        for strategy in ("A", "B"):
            pos, rotvec, grip = strategy_path(strategy, start, goal, spec.frames)
            t = pd.DataFrame({"demo": f"ref-{i:03d}", "embodiment": "robot", "frame": np.arange(spec.frames)})
            t[EE_POS], t[EE_ROTVEC], t[GRIPPER] = pos, rotvec, grip
            t[["obj_target_x", "obj_target_y", "obj_target_z"]] = np.broadcast_to(goal, (spec.frames, 3))
            tables[strategy].append(t)
    out = []
    for strategy in ("A", "B"):
        ch = build_chunks(pd.concat(tables[strategy], ignore_index=True), cfg_chunk)
        out.append(ch.subset(ch.frame == 0))
    return out[0], out[1]


def strategy_distance(policy, ref_a: ChunkSet, ref_b: ChunkSet, scale: LimitsNormalizer, seed: int = 0) -> dict:
    """Sampled first chunks vs the A and B references: RMS distance in `scale`'s [-1, 1] units
    (one normalizer shared by every method, so numbers compare across methods)."""
    pred = torch.from_numpy(policy.predict_chunk(ref_a.obs, seed=seed))
    norm = scale.normalize
    d_a = (norm(pred) - norm(ref_a.actions)).square().mean(dim=(1, 2)).sqrt()
    d_b = (norm(pred) - norm(ref_b.actions)).square().mean(dim=(1, 2)).sqrt()
    return {"dist_to_a": float(d_a.mean()), "dist_to_b": float(d_b.mean()),
            "fraction_b_like": float((d_b < d_a).float().mean())}


def objective_study(chunks: ChunkSet, spec: SyntheticSpec, base_cfg: TrainConfig, *, kstar: np.ndarray,
                    methods: Sequence[str] = ("naive", "xdiffusion"), n_eval: int = 64, seed: int = 0) -> dict:
    ref_a, ref_b = reference_first_chunks(spec, base_cfg.chunk, n_eval, seed + 100)
    scale = LimitsNormalizer.fit(chunks.actions)
    out = {}
    for method in methods:
        cfg = dataclasses.replace(base_cfg, method=method)
        run = train_policy(chunks, cfg, kstar=kstar if method == "xdiffusion" else None)
        out[method] = strategy_distance(run.policy, ref_a, ref_b, scale, seed=seed)
    return out


def make_study_data(spec: SyntheticSpec = SyntheticSpec(), seed: int = 0, chunk_cfg=None
                    ) -> tuple[ChunkSet, dict[str, str]]:
    frame, strategy_of = make_two_strategy_frame(spec, seed=seed)
    # The synthetic q_t has small rotations (no axis-angle flip), so the study keeps the schema's q_t.
    return build_chunks(frame, chunk_cfg or ChunkConfig(rotation="rotvec")), strategy_of
