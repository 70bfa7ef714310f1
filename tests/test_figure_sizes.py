"""Plots in asset metadata read at a glance: at least 600 px wide, titled, axes labelled (with units), a legend
where there is more than one series (pipeline.figures through assets_defs.stages.common.figure_metadata)."""

from __future__ import annotations

import base64

import cv2
import numpy as np
import pandas as pd
import pytest

from assets_defs.stages.common import figure_metadata
from pipeline import figures


def _trajectory() -> pd.DataFrame:
    s = np.linspace(0, 1, 60)
    return pd.DataFrame({"ee_pos_x": 0.4 + 0.2 * s, "ee_pos_y": 0.1 * np.sin(3 * s), "ee_pos_z": 0.2 - 0.1 * s,
                         "gripper": (s > 0.5).astype(float)})


def _figures():
    yield "human_trajectory/push_plate-human-0000", figures.trajectory_3d(_trajectory()), 2
    yield "kstar_annotations/push_plate_histogram", figures.kstar_histogram(np.array([0, 3, 3, 100]), 100), 1
    yield "policy_naive/push_plate_loss", figures.curves(np.arange(20), {"stage a": np.ones(20), "stage b": np.ones(20)},
                                                         "training step", "loss (MSE)", title="loss"), 2
    yield ("kstar_classifier/push_plate_accuracy_vs_k",
           figures.curves(np.arange(20), {"held-out demos": np.linspace(1, .5, 20)}, "diffusion step k",
                          "balanced accuracy (fraction)", hline=0.5, hline_label="chance"), 2)
    points = pd.DataFrame({"frame": np.repeat(np.arange(30), 2), "reproj_err_px": np.linspace(1, 3, 60)})
    yield "keypoints_3d/push_plate-human-0000", figures.reprojection_over_time(points), 1


@pytest.mark.parametrize("index", range(5))
def test_a_metadata_plot_is_at_least_600_px_wide_titled_and_labelled(index):
    name, fig, series = list(_figures())[index]
    axes = fig.axes
    assert all(ax.get_xlabel() and ax.get_ylabel() for ax in axes), name
    assert all("(" in ax.get_ylabel() for ax in axes), (name, [ax.get_ylabel() for ax in axes])  # a unit
    if series > 1:
        assert all(ax.get_legend() is not None for ax in axes), name
    meta = figure_metadata(fig, name)
    assert fig.get_suptitle().startswith(name.replace("/", " · "))
    png = base64.b64decode(meta[f"plot/{name}"].value.split("base64,")[1].rstrip(")"))
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape[1] >= 600, (name, image.shape)
