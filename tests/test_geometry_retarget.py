"""Retargeting: hand frame, grasp point, gripper hysteresis, rotation forms, robot FK, unified schema."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.errors import DataError
from pipeline.geometry import retarget as rt
from builders import synthetic_rig as syn
from pipeline.geometry.rig import rotation_angle_deg
from pipeline.io.layout import DemoMeta
from pipeline.schema import EE_POS, EE_QUAT, EE_ROT6D, EE_ROTVEC, Q_COLUMNS, UNIFIED_TRAJECTORY_COLUMNS


def _points_table(kp3):
    F = len(kp3)
    return pd.DataFrame({"demo": "d", "frame": np.repeat(np.arange(F), 21), "timestamp": np.repeat(np.arange(F) / 10, 21),
                         "joint": np.tile(np.arange(21), F), "x": kp3[..., 0].ravel(), "y": kp3[..., 1].ravel(),
                         "z": kp3[..., 2].ravel(), "reproj_err_px": 0.0, "num_views": 2, "status": "measured"})


def _hand(frames=50, seed=0):
    R, wrist, aperture = syn.hand_track(frames, np.random.default_rng(seed))
    return R, syn.hand_keypoints(R, wrist, aperture)


def test_noise_free_hand_gives_the_exact_tcp_pose():
    R_L, kp3 = _hand()
    traj = rt.retarget_hand(_points_table(kp3), demo="d", task="push_plate")
    assert list(traj.columns) == [*UNIFIED_TRAJECTORY_COLUMNS, rt.POSE_UNCERTAINTY]
    offset = np.asarray(rt.RetargetConfig().hand_to_ee_rotation)
    R_true = R_L @ offset
    R = rt.matrix_from_rot6d(traj[EE_ROT6D].to_numpy())
    assert rotation_angle_deg(R, R_true).max() < 1e-4
    np.testing.assert_allclose(traj[EE_POS].to_numpy(), (kp3[:, 4] + kp3[:, 8]) / 2, atol=1e-12)
    from scipy.spatial.transform import Rotation

    np.testing.assert_allclose(Rotation.from_rotvec(traj[EE_ROTVEC].to_numpy()).as_matrix(), R_true, atol=1e-9)


def test_default_offset_is_the_simulators():
    from pipeline.sim.hand import HAND_TO_EE_ROTATION

    np.testing.assert_array_equal(np.asarray(rt.RetargetConfig().hand_to_ee_rotation), HAND_TO_EE_ROTATION)


def test_offset_is_configurable():
    R_L, kp3 = _hand(frames=5)
    flip = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
    traj = rt.retarget_hand(_points_table(kp3), demo="d", task="t", config=rt.RetargetConfig(hand_to_ee_rotation=flip))
    R = rt.matrix_from_rot6d(traj[EE_ROT6D].to_numpy())
    assert rotation_angle_deg(R, R_L @ np.asarray(flip)).max() < 1e-4


def test_gripper_hysteresis():
    width = np.array([0.08, 0.055, 0.045, 0.052, 0.058, 0.065, 0.02, np.nan, 0.03])
    closed = rt.gripper_hysteresis(width, close_below=0.05, open_above=0.06)
    np.testing.assert_array_equal(closed, [0, 0, 1, 1, 1, 0, 1, 1, 1])


def test_gripper_state_follows_the_pinch():
    _, kp3 = _hand(frames=80)
    distance = np.linalg.norm(kp3[:, 4] - kp3[:, 8], axis=1)
    traj = rt.retarget_hand(_points_table(kp3), demo="d", task="t")
    assert traj["gripper"].iloc[0] == 0.0 and traj["gripper"].max() == 1.0
    assert np.mean(traj["gripper"].to_numpy() == (distance < 0.055)) > 0.95
    assert traj["gripper_width"].max() <= rt.PANDA_MAX_WIDTH


def test_rotation_forms_round_trip_and_quaternion_is_continuous():
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(np.linspace([0, 0, 0], [0, 0, 2 * np.pi], 50)).as_matrix()
    np.testing.assert_allclose(rt.matrix_from_rot6d(rt.rot6d_from_matrix(R)), R, atol=1e-12)
    q = rt.continuous_quat_wxyz(R)
    assert (np.sum(q[1:] * q[:-1], axis=1) > 0).all()


def test_actions_are_next_states():
    _, kp3 = _hand(frames=10)
    q, a = rt.q_and_actions(rt.retarget_hand(_points_table(kp3), demo="d", task="t"))
    assert q.shape == (10, 7) and a.shape == (9, 7)
    np.testing.assert_array_equal(a, q[1:])


def _robot_episode(n=20, seed=0):
    rng = np.random.default_rng(seed)
    home = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])
    q = home + np.cumsum(rng.normal(0, 0.02, (n, 7)), axis=0)
    T = rt.panda_fk(q)
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    ep = pd.DataFrame({"frame": np.arange(n, dtype=np.int32), "timestamp": np.arange(n) / 10.0,
                       **{f"joint_pos_{i}": q[:, i] for i in range(7)}, "gripper_width": 0.08,
                       "gripper_command": (np.arange(n) > n // 2).astype(np.int8)})
    for k, c in enumerate(EE_POS):
        ep[c] = T[:, k, 3]
    for k, c in enumerate(EE_QUAT):
        ep[c] = xyzw[:, [3, 0, 1, 2][k]]
    meta = DemoMeta("push_plate-robot-0000", "robot", "push_plate", "calib_000", ("cam0", "cam1"), 10.0, n,
                    {"robot": {"urdf": "example-robot-data:panda", "ee_frame": "panda_hand_tcp"}})
    return ep, meta, T


def test_robot_fk_and_logged_poses_agree():
    ep, meta, T = _robot_episode()
    logged = rt.robot_trajectory(ep, meta)
    fk = rt.robot_trajectory(ep.drop(columns=EE_POS + EE_QUAT), meta)
    np.testing.assert_allclose(logged[Q_COLUMNS].to_numpy(), fk[Q_COLUMNS].to_numpy(), atol=1e-9)
    assert list(fk.columns) == [*UNIFIED_TRAJECTORY_COLUMNS, rt.POSE_UNCERTAINTY] and (fk[rt.POSE_UNCERTAINTY] == 0).all() and set(fk["embodiment"]) == {"robot"}
    assert fk["gripper"].tolist() == (np.arange(20) > 10).astype(float).tolist()
    # The TCP is 10.34 cm past the flange along the hand's z axis.
    flange = rt.panda_fk(ep[[f"joint_pos_{i}" for i in range(7)]].to_numpy(), "panda_hand")
    np.testing.assert_allclose(np.linalg.norm(T[:, :3, 3] - flange[:, :3, 3], axis=1), 0.1034, atol=1e-9)


def test_robot_bad_ee_frame_and_quaternion():
    ep, meta, _ = _robot_episode(n=3)
    bad = DemoMeta(*[getattr(meta, f) for f in ("demo_id", "embodiment", "task", "calibration", "cameras", "fps",
                                                   "num_frames")], {"robot": {"ee_frame": "nope"}})
    with pytest.raises(DataError, match="nope"):
        rt.robot_trajectory(ep.drop(columns=EE_POS + EE_QUAT), bad)
    ep["ee_quat_w"] = 3.0
    with pytest.raises(DataError) as err:
        rt.robot_trajectory(ep, meta)
    assert err.value.field == "ee_quat_w" and err.value.demo == meta.demo_id


def _rigid_hand(frames=40, seed=1):
    """A moving, turning hand that holds its pinch (fingertips fixed in the hand frame)."""
    R, wrist, _ = syn.hand_track(frames, np.random.default_rng(seed))
    return syn.hand_keypoints(R, wrist, np.full(frames, 0.3))


def test_hidden_palm_joints_come_back_from_the_rigid_palm_fit():
    kp3 = _rigid_hand()
    hidden = kp3.copy()
    hidden[5:15, rt.PINKY_MCP] = np.nan
    hidden[20:30, rt.RING_MCP] = np.nan
    hidden[33, [rt.WRIST, rt.INDEX_MCP]] = np.nan  # three palm points left: fewer than the fit needs
    hidden[36:38, rt.WRIST] = np.nan  # the four MCPs alone are nearly a line: their roll is undetermined
    filled, which = rt.fill_palm(hidden)
    np.testing.assert_allclose(filled[5:15, rt.PINKY_MCP], kp3[5:15, rt.PINKY_MCP], atol=1e-9)
    np.testing.assert_allclose(filled[20:30, rt.RING_MCP], kp3[20:30, rt.RING_MCP], atol=1e-9)
    assert which[5:15].all() and which[20:30].all() and not which[:5].any()
    assert not which[33] and np.isnan(filled[33, rt.WRIST]).all()
    assert not which[36:38].any() and np.isnan(filled[36:38, rt.WRIST]).all()
    loose, _ = rt.fill_palm(hidden, min_spread=0.0)  # without the guard the line case is filled anyway
    assert np.isfinite(loose[36:38, rt.WRIST]).all()


def test_hidden_fingertips_are_filled_in_the_hand_frame_up_to_the_gap_limit():
    kp3 = _rigid_hand()
    ts = np.arange(len(kp3)) / 10
    hidden = kp3.copy()
    hidden[8:20, 4] = np.nan  # thumb tip behind the object for 1.2 s while the hand turns
    hidden[25:28, 8] = np.nan
    filled, which = rt.fill_occluded_fingertips(hidden, ts, max_gap_s=2.0)
    np.testing.assert_allclose(filled[8:20, 4], kp3[8:20, 4], atol=1e-9)  # exact: the pinch is held
    np.testing.assert_allclose(filled[25:28, 8], kp3[25:28, 8], atol=1e-9)
    assert which[8:20].all() and which[25:28].all() and which.sum() == 15
    short, _ = rt.fill_occluded_fingertips(hidden, ts, max_gap_s=1.0)  # 1.2 s gap is over the limit
    assert np.isnan(short[8:20, 4]).all() and np.isfinite(short[25:28, 8]).all()
    traj = rt.retarget_hand(_points_table(hidden), demo="d", task="push_plate")
    np.testing.assert_allclose(traj[EE_POS].to_numpy(), (kp3[:, 4] + kp3[:, 8]) / 2, atol=1e-9)
    off = rt.retarget_hand(_points_table(hidden), demo="d", task="push_plate",
                           config=rt.RetargetConfig(fingertip_fill_max_gap_s=0.0))
    assert off[EE_POS].isna().any(axis=1).sum() == 15


def test_weighted_palm_fit_trusts_confident_joints_over_low_confidence_ones():
    """Three palm joints measured only from low-confidence views (off by 2 cm) and two confident ones:
    the rigid fit weighted by sigma puts the low-confidence joints back near the truth."""
    kp3 = _rigid_hand(frames=30)
    noisy = kp3.copy()
    trusted = np.ones(kp3.shape[:2], bool)
    sigma = np.full(kp3.shape[:2], 0.003)
    rng = np.random.default_rng(0)
    low = [rt.MIDDLE_MCP, rt.RING_MCP, rt.PINKY_MCP]
    noisy[10:25, low] += rng.normal(0, 0.02 / np.sqrt(3), (15, 3, 3))
    trusted[10:25, low] = False
    sigma[10:25, low] = 0.02
    fitted, which = rt.fill_palm(noisy, trusted=trusted, sigma=sigma)
    assert which[10:25].all() and not which[:10].any()
    before = np.linalg.norm(noisy[10:25, low] - kp3[10:25, low], axis=-1)
    after = np.linalg.norm(fitted[10:25, low] - kp3[10:25, low], axis=-1)
    assert np.median(after) < 0.5 * np.median(before)
    np.testing.assert_allclose(fitted[10:25, [rt.WRIST, rt.INDEX_MCP]], kp3[10:25, [rt.WRIST, rt.INDEX_MCP]])


def test_pose_smoothing_takes_out_jitter_and_keeps_smooth_motion():
    """RetargetConfig position/rotation_smooth_window: frame-to-frame noise on a smooth hand track shrinks toward the
    truth, a quadratic track passes unchanged (order-2 Savitzky-Golay), and untracked frames stay untracked."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 4.0, 41)
    true_pos = np.stack([0.4 + 0.05 * t, 0.1 * t ** 2 / 16, 0.3 - 0.02 * t], axis=1)
    true_rot = Rotation.from_rotvec(np.stack([np.pi * np.ones_like(t), 0.1 * t, 0.05 * t], axis=1)).as_matrix()
    noisy_pos = true_pos + rng.normal(0, 0.003, true_pos.shape)
    noisy_rot = Rotation.from_rotvec(rng.normal(0, 0.04, (len(t), 3))).as_matrix() @ true_rot
    noisy_pos[20] = np.nan  # a frame without a pose splits the track in two runs
    pos, rot = rt.smooth_pose(noisy_pos, noisy_rot, 7, 15)
    assert np.isnan(pos[20]).all()
    ok = np.isfinite(noisy_pos).all(axis=1)
    err = lambda p: np.linalg.norm(p[ok] - true_pos[ok], axis=1).mean()  # noqa: E731
    assert err(pos) < 0.7 * err(noisy_pos)
    noisy_angle = rotation_angle_deg(noisy_rot[ok], true_rot[ok]).mean()
    assert rotation_angle_deg(rot[ok], true_rot[ok]).mean() < 0.6 * noisy_angle
    clean_pos, clean_rot = rt.smooth_pose(true_pos, true_rot, 7, 1)
    assert np.allclose(clean_pos, true_pos, atol=1e-9) and np.allclose(clean_rot, true_rot)
    off_pos, off_rot = rt.smooth_pose(noisy_pos, noisy_rot, 0, 0)
    assert np.array_equal(off_pos, noisy_pos, equal_nan=True) and np.array_equal(off_rot, noisy_rot)
