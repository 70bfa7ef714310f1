"""Small evaluation helpers."""

from __future__ import annotations

import numpy as np
from scipy.stats import rankdata


def auroc(scores_positive: np.ndarray, scores_negative: np.ndarray) -> float:
    """P(score_pos > score_neg) + 0.5 P(tie): the Mann-Whitney AUROC (ties handled by mid-ranks)."""
    pos, neg = np.asarray(scores_positive, float), np.asarray(scores_negative, float)
    if len(pos) == 0 or len(neg) == 0:
        raise ValueError("AUROC needs at least one positive and one negative score")
    ranks = rankdata(np.concatenate([pos, neg]))
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))
