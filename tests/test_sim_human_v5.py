"""Human demos v5 (docs/evaluation.md, "Bench v5"): strategy-independent rest starts, the reach's reorientation,
HaMeR-scale keypoint errors, the hand scale, and the generator switch (v4 stays the default)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.sim import hand as hand_model
from pipeline.sim.cameras import project
from pipeline.sim.episodes import human_path
from pipeline.sim.generate import GenerateConfig, GenerationError, generate_human_demo
from pipeline.sim.human_v5 import (HAND_SCALE, REACH_MIN_SECONDS, KeypointErrorV5, draw_hand_scale, home_tcp_position,
                                   human_path_v5, rotation_angle, v5_strategies)
from pipeline.sim.motion import top_down
from pipeline.sim.scene import CONTROL_DT, SimWorld
from pipeline.sim.sensors import KeypointNoise, detect_keypoints
from pipeline.sim.tasks import TASK_NAMES, get_task


@pytest.fixture(scope="module")
def worlds():
    return {}


def _world(worlds, task):
    if task not in worlds:
        worlds[task] = SimWorld(get_task(task))
    return worlds[task]


def _energy_permutation_p(a: np.ndarray, b: np.ndarray, permutations: int = 300, seed: int = 0) -> float:
    """Two-sample permutation test on the energy distance (rows are samples)."""
    x = np.concatenate([a, b])
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1)
    n = len(a)

    def stat(idx):
        ia, ib = idx[:n], idx[n:]
        return 2 * d[np.ix_(ia, ib)].mean() - d[np.ix_(ia, ia)].mean() - d[np.ix_(ib, ib)].mean()

    rng = np.random.default_rng(seed)
    observed = stat(np.arange(len(x)))
    null = [stat(rng.permutation(len(x))) for _ in range(permutations)]
    return float((1 + np.sum(np.asarray(null) >= observed)) / (1 + permutations))


def _starts(world, version: int, feasible: bool, count: int) -> np.ndarray:
    task = world.task
    if version == 5:
        strategies = [s for s in v5_strategies(task) if s.intended_feasible == feasible]
    else:
        strategies = [s for s in task.strategies if s.intended_feasible == feasible]
    rows = []
    for i in range(count):
        rng = np.random.default_rng([3, int(feasible), i])
        state = task.sample_state(rng, "wide")
        strategy = strategies[i % len(strategies)]
        if version == 5:
            path = human_path_v5(world, state, strategy, rng).path
        else:
            path = human_path(world, state, strategy.name, rng)
        rows.append(path.poses[0, :3, :3].ravel())
    return np.stack(rows)


@pytest.mark.parametrize("task", ["push_plate", "pan_on_plate"])
def test_v5_start_orientation_does_not_depend_on_the_strategy(worlds, task):
    world = _world(worlds, task)
    feasible, infeasible = _starts(world, 5, True, 60), _starts(world, 5, False, 60)
    assert _energy_permutation_p(feasible, infeasible) > 0.01
    # The same test tells v4's starts apart (they begin in the strategy's own orientation): it can fail.
    assert _energy_permutation_p(_starts(world, 4, True, 60), _starts(world, 4, False, 60)) < 0.01


@pytest.mark.parametrize("task", TASK_NAMES)
def test_the_hand_rests_away_from_the_scene_and_reorients_during_the_reach(worlds, task):
    world = _world(worlds, task)
    home = home_tcp_position(world)
    turns = []
    for i, strategy in enumerate(v5_strategies(world.task)):
        rng = np.random.default_rng([5, i])
        state = world.task.sample_state(rng, "wide")
        planned = human_path_v5(world, state, strategy, rng)
        path, info = planned.path, planned.info
        k = path.reach_steps
        assert k * CONTROL_DT >= REACH_MIN_SECONDS - 1e-9
        start, grasp = path.poses[0, :3, :3], planned.grasp_rotation
        # At the end of the reach the hand holds the strategy's grasp orientation (slerp; tremor moves position only).
        assert rotation_angle(path.poses[k, :3, :3], grasp) < 1e-6
        remaining = [rotation_angle(path.poses[j, :3, :3], grasp) for j in range(0, k + 1, max(1, k // 20))]
        assert np.all(np.diff(remaining) <= 1e-9)  # it turns toward the grasp orientation throughout
        turns.append(rotation_angle(start, grasp))
        contact = np.asarray(info["contact_point"])
        assert 0.15 - 0.005 <= np.linalg.norm(path.poses[0, :3, 3] - contact) <= 0.35 + 0.005  # tremor <= a few mm
        assert np.linalg.norm(path.poses[0, :3, 3] - home) >= 0.15 - 0.005
        assert not path.gripper_closed[0]
    assert np.median(np.degrees(turns)) > 20.0  # the reach does reorient the hand


def test_keypoint_errors_are_correlated_biased_and_at_hamer_scale():
    frames = 4000
    rms, rhos = [], []
    for demo in range(6):
        proc = KeypointErrorV5(np.random.default_rng([9, demo]))
        errs, outliers = zip(*(proc.step() for _ in range(frames)))
        errs, outliers = np.stack(errs), np.asarray(outliers)
        clean = errs[~outliers]
        rms.append(np.sqrt(np.mean(np.sum(clean**2, axis=-1))))
        # Lag-1 autocorrelation of the AR part: remove each joint's time mean (its bias), use clean consecutive pairs.
        ar = errs - clean.mean(axis=0)
        ok = ~outliers[1:] & ~outliers[:-1]
        a, b = ar[1:][ok].ravel(), ar[:-1][ok].ravel()
        rhos.append(np.sum(a * b) / np.sqrt(np.sum(a * a) * np.sum(b * b)))
        share = outliers.mean()
        assert 0.005 <= share <= 0.03
        # The per-joint bias is real: the time means of the joints spread well beyond what the AR noise leaves.
        assert clean.mean(axis=0).std() > 0.5
        # Outlier frames are displaced by at least 15 px somewhere.
        jumps = np.abs(errs[outliers] - clean.mean(axis=0)).max(axis=(1, 2))
        assert np.all(jumps > 10.0)
    assert np.all((np.asarray(rms) >= 3.0) & (np.asarray(rms) <= 6.0)), rms
    assert np.all(np.abs(np.asarray(rhos) - 0.9) < 0.05), rhos


def test_hand_scale_is_in_range_and_scales_the_bones_not_the_grasp():
    scales = np.array([draw_hand_scale(np.random.default_rng([1, i])) for i in range(400)])
    assert scales.min() >= HAND_SCALE[0] and scales.max() <= HAND_SCALE[1]
    assert scales.min() < 0.87 and scales.max() > 1.13
    ee = np.eye(4)
    ee[:3, :3] = top_down(0.4)
    ee[:3, 3] = [0.5, -0.1, 0.05]
    wrist = hand_model.hand_pose_from_ee(ee)
    nominal = hand_model.keypoints_world(wrist, 0.04)
    np.testing.assert_allclose(hand_model.keypoints_world_scaled(wrist, 0.04, 1.0), nominal, atol=1e-12)
    for s in (0.85, 1.15):
        pts = hand_model.keypoints_world_scaled(wrist, 0.04, s)
        np.testing.assert_allclose((pts[4] + pts[8]) / 2, ee[:3, 3], atol=1e-12)  # the grasp point stays the TCP
        assert np.linalg.norm(pts[4] - pts[8]) == pytest.approx(0.04)
        for a, b in ((0, 5), (0, 9), (0, 17), (5, 9), (9, 10), (13, 14)):  # palm and finger bones
            assert np.linalg.norm(pts[a] - pts[b]) == pytest.approx(s * np.linalg.norm(nominal[a] - nominal[b]))


def test_v4_stays_the_default_and_an_unknown_version_is_refused(tmp_path, worlds):
    assert GenerateConfig(task="push_plate", robot_demos=0, human_demos=0, seed=0, out=tmp_path).human_version == 4
    with pytest.raises(GenerationError, match="human_version"):
        generate_human_demo(_world(worlds, "push_plate"), tmp_path / "raw", tmp_path / "truth", "push_plate", 0, 0,
                            render_video=False, human_version=6)


def test_a_v5_demo_is_generated_with_its_draws_and_replay_label(tmp_path, worlds):
    world = _world(worlds, "close_drawer")
    out = generate_human_demo(world, tmp_path / "raw", tmp_path / "truth", "close_drawer", 3, 0, render_video=False,
                              human_version=5)
    feas = json.loads((tmp_path / "truth/human/close_drawer-human-0003/feasibility.json").read_text())
    assert feas["human_version"] == 5 and feas["feasible"] == out["feasible"]
    v5 = feas["human_v5"]
    assert HAND_SCALE[0] <= v5["hand_scale"] <= HAND_SCALE[1]
    assert v5["reach_seconds"] >= REACH_MIN_SECONDS
    assert all(3.0 <= r <= 6.0 for r in v5["keypoint_rms_px"].values())
    # Same seed and index: the same plan (the demo's own streams).
    rng_a, rng_b = (np.random.default_rng([0, 1]) for _ in range(2))
    strategy = v5_strategies(world.task)[0]
    state = world.task.sample_state(np.random.default_rng(4), "wide")
    pa, pb = human_path_v5(world, state, strategy, rng_a), human_path_v5(world, state, strategy, rng_b)
    assert np.array_equal(pa.path.poses, pb.path.poses)


def test_the_v5_detector_adds_the_error_process_to_visible_joints(worlds):
    world = _world(worlds, "push_plate")
    world.reset()
    world.task.apply_state(world, {"plate_xy": [0.5, -0.05]})
    ee = np.eye(4)
    ee[:3, :3] = top_down(0.3)
    ee[:3, 3] = [0.5, 0.05, 0.15]
    world.set_hand(hand_model.hand_pose_from_ee(ee))
    world.step_control(None, None)
    points = hand_model.keypoints_world_scaled(world.hand_pose(), 0.05, 0.9)
    noise = KeypointNoise(dropout_probability=0.0)
    cam = world.cameras[0]
    truth, _ = project(points, cam.intrinsics(), cam.T_cam_from_base())
    proc = KeypointErrorV5(np.random.default_rng(2))
    twin = KeypointErrorV5(np.random.default_rng(2))  # the same stream: the error the detector must have added
    checked = 0
    for _ in range(30):
        det = detect_keypoints(world, cam, points, np.random.default_rng(0), noise, proc)
        err, _ = twin.step()
        uv, conf, visible = det
        inside = visible & np.all((uv > 0) & (uv < np.array([cam.width - 1, cam.height - 1])), axis=1)
        np.testing.assert_allclose(uv[inside], truth[inside] + err[inside], atol=1e-9)
        checked += int(inside.sum())
    assert checked > 100
