"""A push_plate palm-up scoop demo, its fingers hidden by the plate in one camera: the hand keeps a
3D pose, so the demo passes the trajectory check and its TCP stays within 2 cm of the truth."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from pipeline.geometry.keypoints import IngestConfig, ingest_demo
from pipeline.geometry.retarget import POSE_UNCERTAINTY, retarget_hand
from pipeline.geometry.rig import load_rig
from pipeline.geometry.triangulation import STATUS_LOW_CONFIDENCE, TriangulationConfig, triangulate_demo
from pipeline.io.layout import list_demos, read_meta
from pipeline.schema import EE_POS, INDEX_TIP, MIDDLE_MCP, PINKY_MCP, RING_MCP, THUMB_TIP, WRIST

MAX_NON_FINITE = 0.25  # assets_defs/stages/quality.py: the blocking trajectory_jumps limit
MAX_EE_SPEED_M_S = 2.0
RETARGET_JOINTS = [WRIST, THUMB_TIP, 5, INDEX_TIP, MIDDLE_MCP, RING_MCP, PINKY_MCP]


@pytest.fixture(scope="module")
def scoop(tmp_path_factory):
    from pipeline.sim.generate import GenerateConfig, generate

    out = tmp_path_factory.mktemp("scoop")
    summary = generate(GenerateConfig(task="push_plate", robot_demos=0, human_demos=1, seed=0, out=out,
                                      workers=1, render_video=False), progress=False)
    assert summary["strategy"].tolist() == ["scoop_and_carry"]  # seed 0, index 0: the palm-up scoop
    return out


def _run(root, config: TriangulationConfig):
    raw, truth = root / "raw", root / "truth"
    demo = list_demos(raw, "human")[0]
    meta = read_meta(raw, "human", demo)
    rig = load_rig(truth / "calibration" / meta.calibration / "rig.json")
    sizes = {n: (c.width, c.height) for n, c in rig.cameras.items()}
    points = triangulate_demo(ingest_demo(raw, demo, sizes, IngestConfig(), meta=meta), rig, config,
                              num_frames=meta.num_frames)
    return meta, points, retarget_hand(points, demo=demo, task=meta.task)


def _problems(traj: pd.DataFrame) -> tuple[float, float]:
    pos = traj.sort_values("frame")[EE_POS].to_numpy(float)
    t = traj.sort_values("frame")["timestamp"].to_numpy(float)
    finite = np.isfinite(pos).all(axis=1)
    step = np.linalg.norm(np.diff(pos[finite], axis=0), axis=1) / np.maximum(np.diff(t[finite]), 1e-6)
    return float(1.0 - finite.mean()), float(step.max())


def _occluded_frames(root, demo: str, num_frames: int) -> np.ndarray:
    k3 = pd.read_parquet(root / "truth" / "human" / demo / "keypoints3d.parquet")
    views = sum(k3[c].to_numpy().reshape(num_frames, 21).astype(int) for c in k3.columns if c.startswith("visible_"))
    return (views[:, RETARGET_JOINTS] < 2).any(axis=1)


def test_scoop_demo_keeps_its_pose_and_passes_the_trajectory_check(scoop):
    meta, points, traj = _run(scoop, TriangulationConfig())
    non_finite, speed = _problems(traj)
    assert non_finite <= MAX_NON_FINITE and speed <= MAX_EE_SPEED_M_S, (non_finite, speed)
    occluded = _occluded_frames(scoop, meta.demo_id, meta.num_frames)
    assert occluded.mean() > 0.3  # the plate really hides the hand in a camera for much of the demo
    assert (points["status"] == STATUS_LOW_CONFIDENCE).any()
    true = pd.read_parquet(scoop / "truth" / "human" / meta.demo_id / "trajectory.parquet").set_index("frame")
    est = traj.set_index("frame").reindex(true.index)
    err = np.linalg.norm(est[EE_POS].to_numpy() - true[EE_POS].to_numpy(), axis=1)[occluded]
    assert np.isfinite(err).mean() >= 0.9
    assert np.nanmedian(err) <= 0.02 and np.nanpercentile(err, 90) <= 0.04
    # The uncertainty column is larger where the hand is hidden than where it is seen.
    sigma = est[POSE_UNCERTAINTY].to_numpy()
    assert np.isfinite(sigma[np.isfinite(est[EE_POS[0]].to_numpy())]).all()
    assert np.nanmedian(sigma[occluded]) > np.nanmedian(sigma[~occluded])


def test_hard_confidence_cut_loses_the_scoop_demo(scoop):
    """The old behaviour (views under min_confidence skipped, no fallback) blocks this demo."""
    _, _, traj = _run(scoop, TriangulationConfig(fallback_min_confidence=0.0))
    non_finite, _ = _problems(traj)
    assert non_finite > MAX_NON_FINITE


def test_tracked_scoop_is_judged_infeasible_by_the_replay(scoop):
    """Now that it reaches the feasibility replay, the palm-up scoop is caught there (as the truth says)."""
    from pipeline.geometry.feasibility import FeasibilityConfig, replay_trajectory

    meta, _, traj = _run(scoop, TriangulationConfig())
    truth = json.loads((scoop / "truth" / "human" / meta.demo_id / "feasibility.json").read_text())
    result = replay_trajectory(traj, meta.task, meta.raw["scene"], FeasibilityConfig())
    assert truth["feasible"] is False and result.feasible is False
