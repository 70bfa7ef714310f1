"""The SDEdit baseline's per-start human demo is the bench's human (pipeline.eval.sdedit, issue 30 "Bench v5"): bench
v5 runs the generator's v5 human (rest pose and reach, HaMeR-scale keypoint errors) from the test start, bench v4
keeps the v4 human unchanged."""

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.eval import sdedit
from pipeline.eval.bench import BenchConfig
from pipeline.eval.starts import initial_state
from pipeline.geometry.rig import rig_from_json
from pipeline.learning.data import q_columns
from pipeline.sim import hand as hand_model
from pipeline.sim.episodes import human_path, run_human
from pipeline.sim.generate import rig_truth
from pipeline.sim.human_v5 import HAND_SCALE, REACH_MIN_SECONDS, REST_DISTANCE, KeypointNoiseV5
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import SimWorld
from pipeline.sim.sensors import project
from pipeline.sim.tasks import get_task

TASK, STARTS_SEED, ROLLOUT = "push_plate", 7, 0


@pytest.fixture(scope="module")
def world():
    return SimWorld(get_task(TASK))


@pytest.fixture(scope="module")
def demos(world, tmp_path_factory):
    """The v4 and v5 human demos of one start, from the same seed words."""
    state = initial_state(TASK, ROLLOUT, STARTS_SEED)
    words = sdedit.human_demo_seed(STARTS_SEED, TASK, ROLLOUT)
    out = {}
    for version in (4, 5):
        root = tmp_path_factory.mktemp(f"v{version}")
        out[version] = (root, sdedit.simulate_human_demo(TASK, state, root, words, human_version=version))
    return state, words, out


def _detector_errors(world, root: Path, demo) -> dict:
    """Per camera (T, 21, 2): written 2D keypoints minus the true joints' projection; NaN where the joint is not
    truly visible or the detector missed the hand."""
    out = {}
    for cam in world.cameras:
        rows = [json.loads(line) for line in
                (root / "human" / demo.demo_id / cam.name / "keypoints.jsonl").read_text().splitlines()]
        err = np.full((len(rows), 21, 2), np.nan)
        for row in rows:
            if row["hands"]:
                f = row["frame"]
                uv, _ = project(demo.keypoints3d[f], cam.intrinsics(), cam.T_cam_from_base())
                e = np.array(row["hands"][0]["keypoints"])[:, :2] - uv
                e[~demo.visible[cam.name][f]] = np.nan
                err[f] = e
        out[cam.name] = err
    return out


def _median_px(err: np.ndarray) -> float:
    return float(np.nanmedian(np.linalg.norm(err, axis=-1)))


def _lag1(err: np.ndarray, inlier_px: float = 15.0) -> float:
    """Lag-1 correlation over frames of the per-joint error, outlier frames (a displaced finger or hand) left out."""
    a, b = err[:-1].ravel(), err[1:].ravel()
    ok = np.isfinite(a) & np.isfinite(b) & (np.abs(a) < inlier_px) & (np.abs(b) < inlier_px)
    return float(np.corrcoef(a[ok], b[ok])[0, 1])


def test_v5_demo_carries_the_v5_error_model_and_v4_the_v4_one(world, demos):
    _, _, by_version = demos
    root5, v5 = by_version[5]
    root4, v4 = by_version[4]
    assert v5.human_version == 5 and v4.human_version == 4 and v4.human_v5 is None
    info = v5.human_v5
    assert set(info["keypoint_rms_px"]) == {c.name for c in world.cameras}
    lo, hi = KeypointNoiseV5().rms_px
    assert all(lo <= r <= hi for r in info["keypoint_rms_px"].values())
    assert HAND_SCALE[0] <= info["hand_scale"] <= HAND_SCALE[1]
    errors5, errors4 = _detector_errors(world, root5, v5), _detector_errors(world, root4, v4)
    for cam in world.cameras:
        # v4: i.i.d. 1 px on visible joints; v5: bias + AR(1) at HaMeR's scale, correlated frame to frame.
        assert _median_px(errors4[cam.name]) < 2.0 and abs(_lag1(errors4[cam.name])) < 0.2
        assert 2.5 < _median_px(errors5[cam.name]) < 8.0 and _lag1(errors5[cam.name]) > 0.7
    # Same start, same seed words: different demos (the v5 human's own strategy draws and path).
    assert v4.keypoints3d.shape != v5.keypoints3d.shape or not np.allclose(v4.keypoints3d, v5.keypoints3d)


def test_v4_demo_is_the_v4_human_of_the_start(world, demos):
    """The v4 demo is what the v4 human (the task's strategy weights, episodes.human_path, retried from the same
    start) performs from the seed words' stream 0."""
    state, words, by_version = demos
    demo = by_version[4][1]
    task = world.task
    rng = np.random.default_rng([*words, 0])
    weights = np.array([s.weight for s in task.strategies])
    strategy = task.strategies[rng.choice(len(weights), p=weights / weights.sum())]
    for _ in range(demo.attempts):
        path = human_path(world, state, strategy.name, rng)
    assert demo.strategy == strategy.name
    assert run_human(world, state, path, hand_contacts=strategy.hand_contacts).success
    points = []
    log = run_human(world, state, path, hand_contacts=strategy.hand_contacts,
                    on_frame=lambda w, lg: points.append(hand_model.keypoints_world(w.hand_pose(), lg.apertures[-1])))
    assert log.num_frames == len(demo.keypoints3d)
    assert np.array_equal(demo.keypoints3d, np.stack(points))  # the v4 hand: unscaled, the v4 path


@pytest.fixture(scope="module")
def rig(world):
    world.reset(HOME_Q, 0.08)
    return rig_from_json(rig_truth(world, "calib_000"))


def test_v5_reference_starts_at_the_rest_pose_and_reaches(rig):
    run_cfg = BenchConfig(preset="ci", bench_version=5).run_config()
    state = initial_state(TASK, ROLLOUT, STARTS_SEED)
    ref = sdedit.human_reference(TASK, state, ROLLOUT, STARTS_SEED, rig, run_cfg, q_columns(), human_version=5)
    again = sdedit.human_reference(TASK, state, ROLLOUT, STARTS_SEED, rig, run_cfg, q_columns(), human_version=5)
    assert ref.error is None and ref.human_version == 5 and np.array_equal(ref.actions, again.actions)
    info = ref.human_v5
    assert REST_DISTANCE[0] <= info["rest_distance_m"] <= REST_DISTANCE[1]
    assert info["reach_seconds"] >= REACH_MIN_SECONDS
    # The retargeted reference starts where the hand rests: rest_distance_m from the first contact point (to the
    # triangulation and retargeting error), not above the first waypoint as v4's hand does.
    start = ref.actions[0, :3]
    assert abs(np.linalg.norm(start - np.array(info["contact_point"])) - info["rest_distance_m"]) < 0.03
    v4 = sdedit.human_reference(TASK, state, ROLLOUT, STARTS_SEED, rig, run_cfg, q_columns())
    assert v4.human_version == 4 and v4.human_v5 is None
    assert v4.actions.shape != ref.actions.shape or not np.allclose(v4.actions, ref.actions)


@pytest.mark.parametrize("bench_version", [4, 5])
def test_evaluate_sdedit_uses_the_bench_human(monkeypatch, bench_version):
    """evaluate_sdedit simulates each start's human with the bench config's human_version."""
    seen = []

    def fake_reference(task_name, state, rollout, starts_seed, rig, run_cfg, action_columns, human_version=4):
        seen.append(human_version)
        return sdedit.HumanReference(None, error="not simulated by this test", human_version=human_version)

    monkeypatch.setattr(sdedit, "human_reference", fake_reference)
    monkeypatch.setattr(sdedit, "run_rollouts_batched", lambda *a, **k: [])
    policy = SimpleNamespace(action_columns=q_columns(), n_obs_steps=2,
                             cfg=SimpleNamespace(diffusion=SimpleNamespace(num_train_timesteps=100),
                                                 chunk=SimpleNamespace(n_action_steps=8)))
    cfg = BenchConfig(preset="ci", bench_version=bench_version)
    sdedit.evaluate_sdedit(policy, TASK, None, [initial_state(TASK, 0, cfg.starts_seed)], cfg, log=lambda m: None)
    assert seen == [cfg.human_version] == [bench_version]
