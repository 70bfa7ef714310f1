"""PNG plots: loss curves, per-k classifier accuracy, usable fraction of human chunks per k."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from pipeline.io import atomic


def _figure():
    matplotlib.use("Agg", force=False)

    return plt


def _save(fig, path) -> Path:
    path = Path(path)
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    _figure().close(fig)
    return path


def plot_loss_curves(losses: Mapping[str, Sequence[float]], path, *, smooth: int = 50,
                     title: str = "training loss") -> Path:
    """One line per curve, with a running mean over `smooth` steps; log-scale y."""
    plt = _figure()
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for name, values in losses.items():
        v = np.asarray(values, float)
        if len(v) == 0:
            continue
        w = max(1, min(smooth, len(v)))
        ax.plot(np.convolve(v, np.ones(w) / w, mode="valid"), label=name)
    ax.set_yscale("log")
    ax.set_xlabel(f"training step (running mean over {smooth})")
    ax.set_ylabel("loss (log scale)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_accuracy_per_k(curves: Mapping[str, Mapping[str, np.ndarray]], path, *,
                        title: str = "held-out embodiment accuracy per k") -> Path:
    """curves: {label: per_k_accuracy(...) dict}. Plots 'balanced' (and the prior-removed one)."""
    plt = _figure()
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for label, acc in curves.items():
        ax.plot(acc["k"], acc["balanced"], label=label)
        if "balanced_prior_removed" in acc:
            ax.plot(acc["k"], acc["balanced_prior_removed"], "--", label=f"{label} (prior removed)")
    ax.axhline(0.5, color="grey", lw=0.8, ls=":", label="chance (0.5)")
    ax.set_xlabel("diffusion step k")
    ax.set_ylabel("balanced accuracy (fraction)")
    ax.set_ylim(0.3, 1.02)
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_usable_fraction(fractions: Mapping[str, np.ndarray], path, *,
                         title: str = "human chunks usable at k (k >= k*)") -> Path:
    plt = _figure()
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for label, frac in fractions.items():
        ax.plot(np.arange(len(frac)), frac, label=label)
    ax.set_xlabel("diffusion step k")
    ax.set_ylabel("fraction of human chunks usable")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)
