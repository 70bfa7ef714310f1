"""Point Policy and Motion Tracks baselines: their actions round-trip to executable TCP poses against the
simulator's ground truth (Kabsch fit for points, triangulation for tracks), and a CI-sized smoke run of each
(train a few steps on a tiny generated task, then short closed-loop rollouts, batched equal to sequential)."""

import dataclasses

import numpy as np
import pandas as pd
import pytest
import torch

from builders.synthetic_policy import expert_frames
from scipy.spatial.transform import Rotation

from pipeline.eval.starts import initial_state
from pipeline.geometry.rig import rig_from_json
from pipeline.learning import ChunkConfig, TrainConfig, UNetConfig, build_chunks, train_policy
from pipeline.learning import points as P
from pipeline.learning.image_chunks import PROPRIO_TRACKS, image_chunks_like, track_proprio_dim
from pipeline.learning.learning_config import DiffusionConfig, EncoderConfig, OptimConfig
from pipeline.runtime.config import RolloutConfig
from pipeline.runtime.episode import run_rollout, run_rollouts_batched
from pipeline.runtime.executor import action_to_pose
from pipeline.runtime.observer import make_renderer
from pipeline.schema import Q_COLUMNS
from pipeline.sim.generate import rig_truth
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task

TASK = "push_plate"
# Distortion like a real calibration's (the simulator's cameras have none): the lift must undistort.
DISTORTION = np.array([-0.12, 0.05, 0.0015, -0.001, 0.0])


def _rotation_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    return np.degrees(Rotation.from_matrix(np.swapaxes(Ra, -1, -2) @ Rb).magnitude())


@pytest.fixture(scope="module")
def episodes():
    """Two scripted-expert episodes (ground-truth TCP poses) as a unified table, robot and human copies, and a rig
    with distortion."""
    torch.set_num_threads(1)
    world = SimWorld(get_task(TASK))
    robot, poses = expert_frames(TASK, 2, seed=41)
    human = robot.assign(embodiment="human", demo=robot["demo"].str.replace("robot", "human"))
    world.reset(HOME_Q, 0.08)
    rig = rig_from_json(rig_truth(world, "calib_000"))
    rig = dataclasses.replace(rig, cameras={n: dataclasses.replace(c, dist=DISTORTION) for n, c in rig.cameras.items()})
    return pd.concat([robot, human], ignore_index=True), poses, rig, world


def _true_next_poses(table: pd.DataFrame, chunks) -> np.ndarray:
    """(N, H, 4, 4) the ground-truth pose of every chunk action (a_t = q_{t+1}, clamped like build_chunks)."""
    out = np.empty((len(chunks), chunks.horizon, 4, 4))
    n_obs = chunks.obs.shape[1]
    for demo, ep in table.groupby("demo"):
        ep = ep.sort_values("frame")
        T = P.poses_from_columns(ep[Q_COLUMNS].to_numpy(), Q_COLUMNS)
        for i in np.nonzero(chunks.demo == demo)[0]:
            window = np.clip(chunks.frame[i] - (n_obs - 1) + np.arange(chunks.horizon), 0, len(ep) - 1)
            out[i] = T[np.minimum(window + 1, len(ep) - 1)]
    return out


def test_kabsch_recovers_rotations_and_refuses_reflections():
    rng = np.random.default_rng(0)
    R = Rotation.random(20, random_state=3).as_matrix()
    t = rng.normal(size=(20, 3))
    model = rng.normal(size=(6, 3))
    for Ri, ti in zip(R, t):
        Rf, tf = P.kabsch(model, model @ Ri.T + ti)
        assert np.allclose(Rf, Ri, atol=1e-10) and np.allclose(tf, ti, atol=1e-10)
    mirrored = model * np.array([1.0, 1.0, -1.0])  # a reflection of the model: the best *rotation* is returned
    Rf, _ = P.kabsch(model, mirrored)
    assert np.isclose(np.linalg.det(Rf), 1.0)


def test_action_kind_names_what_each_methods_action_columns_hold():
    from pipeline.schema import EE_POS, EE_ROTVEC, GRIPPER

    assert P.action_kind(P.KEYPOINT_COLUMNS + [GRIPPER]) == "keypoints"
    assert P.action_kind(P.track_columns(["top", "front"]) + [GRIPPER]) == "tracks"
    assert P.action_kind(EE_POS + EE_ROTVEC + [GRIPPER]) == "pose"
    assert P.action_kind([]) == "pose"


def test_point_actions_round_trip_to_the_true_tcp_poses(episodes):
    """Kabsch fit of the chunk's gripper-point actions -> the ground-truth TCP pose of each action: within 20 um and
    0.01 deg (float32 chunks); with 2 mm of noise on every coordinate, RMS within 3 mm and 3 deg."""
    table, _, _, _ = episodes
    ch = build_chunks(table, ChunkConfig(state_kind="keypoints"))
    assert ch.action_columns == [*P.KEYPOINT_COLUMNS, "gripper"] and ch.action_dim == 10
    truth = _true_next_poses(table, ch)
    actions = ch.actions.numpy().astype(np.float64).reshape(-1, 10)
    got = np.stack([action_to_pose(a, ch.action_columns)[0] for a in actions]).reshape(truth.shape)
    assert np.abs(got[..., :3, 3] - truth[..., :3, 3]).max() < 2e-5
    assert _rotation_deg(got[..., :3, :3], truth[..., :3, :3]).max() < 0.01
    rng = np.random.default_rng(1)
    noisy = actions.copy()
    noisy[:, :9] += rng.normal(0, 0.002, noisy[:, :9].shape)
    fit = np.stack([P.pose_from_keypoint_action(a, ch.action_columns)[0] for a in noisy]).reshape(truth.shape)
    err = np.linalg.norm(fit[..., :3, 3] - truth[..., :3, 3], axis=-1)
    assert np.sqrt(np.mean(err ** 2)) < 0.003 and err.max() < 0.01
    assert np.sqrt(np.mean(_rotation_deg(fit[..., :3, :3], truth[..., :3, :3]) ** 2)) < 3.0
    # The gripper command is its own dimension; the state still shows the fingertips one opening apart.
    closed = np.array([action_to_pose(a, ch.action_columns)[1] for a in actions])
    assert closed.any() and not closed.all()
    assert [c for c in ch.state_columns if c.startswith("kp_")] == P.KEYPOINT_COLUMNS


def test_track_actions_round_trip_to_the_true_tcp_poses(episodes):
    """Pixel tracks (cv2.projectPoints through a distorted rig) triangulated back (cv2.triangulatePoints) and
    Kabsch-fit -> the ground-truth pose within 0.1 mm and 0.05 deg; with 0.5 px of pixel noise, RMS within 5 mm and
    5 deg."""
    table, _, rig, _ = episodes
    low = build_chunks(table)
    images = {d: np.zeros((int((table["demo"] == d).sum()), 6, 8, 8), np.uint8) for d in low.demos()}
    ch = image_chunks_like(low, images, rig)
    assert ch.action_columns == [*P.track_columns(["cam0", "cam1"]), "gripper"] and ch.action_dim == 13
    assert torch.equal(ch.actions[..., -1], low.actions[..., -1])  # gripper unchanged
    truth = _true_next_poses(table, ch)
    actions = ch.actions.numpy().astype(np.float64).reshape(-1, ch.action_dim)
    got = np.stack([action_to_pose(a, ch.action_columns, rig)[0] for a in actions]).reshape(truth.shape)
    assert np.abs(got[..., :3, 3] - truth[..., :3, 3]).max() < 1e-4
    assert _rotation_deg(got[..., :3, :3], truth[..., :3, :3]).max() < 0.05
    # The tracks are the distorted projections: without the rig's distortion the lift would be off.
    flat_rig = dataclasses.replace(rig, cameras={n: dataclasses.replace(c, dist=np.zeros(5))
                                                 for n, c in rig.cameras.items()})
    off = np.stack([action_to_pose(a, ch.action_columns, flat_rig)[0] for a in actions[:50]])
    assert np.abs(off[:, :3, 3] - truth.reshape(-1, 4, 4)[:50, :3, 3]).max() > 1e-3
    rng = np.random.default_rng(2)
    noisy = actions + np.concatenate([rng.normal(0, 0.5, (len(actions), 12)), np.zeros((len(actions), 1))], axis=1)
    fit = np.stack([P.pose_from_track_action(a, ch.action_columns, rig)[0] for a in noisy]).reshape(truth.shape)
    err = np.linalg.norm(fit[..., :3, 3] - truth[..., :3, 3], axis=-1)
    assert np.sqrt(np.mean(err ** 2)) < 0.005 and err.max() < 0.03
    assert np.sqrt(np.mean(_rotation_deg(fit[..., :3, :3], truth[..., :3, :3]) ** 2)) < 5.0
    # Proprioception: the current gripper points in [-1, 1] image coordinates, in one extra plane.
    assert ch.obs.shape[2] == 7 and PROPRIO_TRACKS in ch.state_columns
    plane = ch.obs[:, :, 6].flatten(2)
    dim = track_proprio_dim(2)
    assert plane[..., :dim - 1].abs().max() <= 1.0 and torch.all(plane[..., dim:] == 0)
    with pytest.raises(Exception, match="rig"):
        action_to_pose(actions[0], ch.action_columns)


def _train(chunks, method: str, **kw):
    cfg = TrainConfig(method=method, num_steps=3, batch_size=8, progress=False, unet=UNetConfig(down_dims=[16, 32]),
                      optim=OptimConfig(warmup_steps=1, lr=1e-3), diffusion=DiffusionConfig(num_inference_steps=3),
                      chunk=ChunkConfig(state_kind=kw.pop("state_kind", "lowdim")), **kw)
    return train_policy(chunks, cfg).policy


def _rollouts_equal(policy, rig, state_kind: str, n: int = 2):
    cfg = RolloutConfig(timeout_factor=0.12, render_scale=0.5, render_samples=0, restore_chroma=False)
    states = [initial_state(TASK, r, 7) for r in range(n)]
    world = SimWorld(get_task(TASK))
    renderer = make_renderer(world, cfg)
    try:
        seq = [run_rollout(policy, world, renderer, rig, s, rollout=r, seed=r, state_kind=state_kind, cfg=cfg)
               for r, s in enumerate(states)]
    finally:
        renderer.close()
    bat = run_rollouts_batched(policy, TASK, rig, states, state_kind=state_kind, cfg=cfg)
    assert [a.to_dict() for a in seq] == [b.to_dict() for b in bat]
    assert all(b.frames > 0 and (b.success or b.failure_mode) for b in bat)
    return bat


def test_pointpolicy_smoke_trains_and_rolls_out(episodes):
    table, _, rig, _ = episodes
    chunks = build_chunks(table, ChunkConfig(state_kind="keypoints"))
    policy = _train(chunks, "pointpolicy", state_kind="keypoints")
    assert policy.action_columns[:9] == P.KEYPOINT_COLUMNS
    _rollouts_equal(policy, rig, "keypoints")


def test_motiontracks_smoke_trains_and_rolls_out(episodes):
    """Track actions, masked images + 2D-point proprioception (the proprio encoder), rolled out with the rig."""
    table, _, rig, _ = episodes
    low = build_chunks(table)
    rng = np.random.default_rng(5)
    images = {d: rng.integers(0, 255, (int((table["demo"] == d).sum()), 6, 48, 48), dtype=np.uint8)
              for d in low.demos()}
    chunks = image_chunks_like(low, images, rig)
    encoder = EncoderConfig(name="masked_image_proprio_cnn", output_dim=16,
                            kwargs={"widths": [4, 8], "proprio_dim": track_proprio_dim(2)})
    policy = _train(chunks, "motiontracks", state_kind="image", encoder=encoder)
    assert policy.obs_shape == (7, 48, 48) and policy.action_columns[0].startswith("trk_cam0_")
    _rollouts_equal(policy, rig, "image", n=2)


def test_fan_in_image_chunks_with_the_store_rig_have_track_actions(tmp_path, episodes):
    """image_state_chunks(store, ..., rig=store_rig(store)): the asset graph's path to Motion Tracks chunks."""
    import json

    from pipeline.errors import DataError
    from pipeline.io.store import OutputStore
    from pipeline.learning.dataset import image_state_chunks, observations_asset, store_rig
    from pipeline.perception.observation_store import observation_rows

    table, _, rig, world = episodes
    store = OutputStore(tmp_path)
    with pytest.raises(DataError, match="calibration session"):
        store_rig(store)
    store.write_json("camera_rig", "calib_000", rig.to_json())
    low = build_chunks(table)
    rng = np.random.default_rng(0)
    for demo in low.demos():
        kind = "robot" if "robot" in demo else "human"
        n = int((table["demo"] == demo).sum())
        obs = pd.concat([observation_rows(demo, cam, rng.integers(0, 255, (n, 24, 24, 3), dtype=np.uint8),
                                          np.zeros((n, 0), bool), ()) for cam in ("cam1", "cam0")])
        store.write_table(observations_asset(kind), demo, obs)
    loaded = store_rig(store)
    assert np.allclose(loaded.cameras["cam1"].dist, DISTORTION)
    chunks, missing = image_state_chunks(store, low, 16, rig=loaded)
    assert not missing and chunks.obs.shape[2:] == (7, 16, 16)
    assert chunks.action_columns == [*P.track_columns(["cam0", "cam1"]), "gripper"]
    direct = image_chunks_like(low, {d: np.zeros((int((table["demo"] == d).sum()), 6, 16, 16), np.uint8)
                                     for d in low.demos()}, rig)
    assert torch.equal(chunks.actions, direct.actions)
    plain, _ = image_state_chunks(store, low, 16)  # no rig: the pose actions and the images only
    assert plain.action_columns == low.action_columns and plain.obs.shape[2] == 6
    store.write_json("camera_rig", "calib_001", json.loads(json.dumps(rig.to_json())))
    with pytest.raises(DataError, match="exactly one"):
        store_rig(store)


def test_a_track_plan_is_lifted_smoothly_without_bending_straight_motion(episodes):
    """poses_from_track_plan (the rollout's plan_targets for track actions): window 1 equals lifting each action
    alone; a straight constant-velocity plan passes through the smoothing unchanged (ends included); with 2 px of
    pixel noise on an 8-action expert plan the smoothed targets are closer to the truth than the per-action ones,
    in rotation most."""
    from pipeline.runtime.executor import plan_targets

    table, _, rig, _ = episodes
    low = build_chunks(table)
    ch = image_chunks_like(low, {d: np.zeros((int((table["demo"] == d).sum()), 6, 8, 8), np.uint8)
                                 for d in low.demos()}, rig)
    truth = _true_next_poses(table, ch)[:, :8]
    plans = ch.actions.numpy().astype(np.float64)[:, :8]
    alone = [action_to_pose(a, ch.action_columns, rig) for a in plans[0]]
    for (T1, c1), (T2, c2) in zip(plan_targets(plans[0], ch.action_columns, rig, 1), alone):
        assert np.array_equal(T1, T2) and c1 == c2
    # A straight line at constant velocity, fixed orientation: unchanged by a 5-action window.
    line = np.repeat(truth[:1, :1], 8, axis=1)[0].copy()
    line[:, :3, 3] += np.linspace(0, 0.08, 8)[:, None] * np.array([1.0, -0.5, 0.2])
    tracks = P.track_rows(line, np.zeros(8), rig)
    cols = [*P.track_columns(sorted(rig.cameras)), "gripper"]
    for (T, _), want in zip(P.poses_from_track_plan(tracks, cols, rig, 5), line):
        assert np.abs(T[:3, 3] - want[:3, 3]).max() < 1e-6 and _rotation_deg(T[:3, :3], want[:3, :3]) < 1e-4
    rng = np.random.default_rng(3)
    noise = np.concatenate([rng.normal(0, 2.0, plans.shape[:2] + (12,)), np.zeros(plans.shape[:2] + (1,))], axis=2)
    errors = {}
    for window in (1, 5):
        got = np.stack([[T for T, _ in P.poses_from_track_plan(p, ch.action_columns, rig, window)]
                        for p in plans + noise])
        errors[window] = (np.median(np.linalg.norm(got[..., :3, 3] - truth[..., :3, 3], axis=-1)),
                          np.median(_rotation_deg(got[..., :3, :3], truth[..., :3, :3])))
    assert errors[5][0] < errors[1][0] and errors[5][1] < 0.8 * errors[1][1], errors
