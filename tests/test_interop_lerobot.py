"""LeRobot v3.0 round trip: export -> read back -> import as raw robot demos, values and video frames compared."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline.errors import DataError
from pipeline.geometry.retarget import panda_fk, robot_trajectory, unified_table
from pipeline.interop.lerobot_dataset import (ACTION, JOINT_POS, STATE, EpisodeInput, ExportConfig, ImportSpec,
                                              LeRobotDatasetFiles, export_lerobot, import_lerobot)
from pipeline.interop.sources import pipeline_episodes
from pipeline.io import layout
from pipeline.perception.video import read_frames
from pipeline.schema import Q_COLUMNS

FPS, W, H = 10, 64, 48
CAMERAS = ("cam0", "cam1")


def _frame(seed: int, t: int, cam: int) -> np.ndarray:
    """A frame that differs clearly from its neighbours: a moving square on a per-demo gradient."""
    y, x = np.mgrid[0:H, 0:W]
    img = np.stack([(x * 4 + seed * 40) % 256, (y * 5 + cam * 90) % 256, np.full_like(x, 60)], axis=-1)
    cx, cy = (5 + 3 * t) % (W - 12), (4 + 2 * t) % (H - 12)
    img[cy:cy + 12, cx:cx + 12] = (250, 250, 250)
    return img.astype(np.uint8)


def _write_frames(folder: Path, seed: int, T: int, cam: int) -> Path:
    (folder / "frames").mkdir(parents=True, exist_ok=True)
    for t in range(T):
        cv2.imwrite(str(folder / "frames" / f"{t:06d}.png"), cv2.cvtColor(_frame(seed, t, cam), cv2.COLOR_RGB2BGR))
    return folder


def _joint_path(T: int, seed: int) -> np.ndarray:
    home = np.array([0.0, -0.6, 0.0, -2.2, 0.0, 1.7, 0.8])
    s = np.linspace(0, 1, T)[:, None]
    return home + 0.3 * np.sin(np.pi * s * (1 + seed)) * np.array([1, 0.5, -0.5, 0.4, 0.3, -0.4, 0.6])


def _robot_raw_demo(raw: Path, demo: str, T: int, seed: int) -> None:
    joints = _joint_path(T, seed)
    episode = pd.DataFrame({"frame": np.arange(T, dtype=np.int32), "timestamp": np.arange(T) / FPS})
    for i, col in enumerate(layout.ROBOT_JOINT_COLUMNS):
        episode[col] = joints[:, i]
    episode["gripper_width"] = np.where(np.arange(T) > T // 2, 0.02, 0.08)
    episode["gripper_command"] = (np.arange(T) > T // 2).astype(np.int8)
    folder = raw / "robot" / demo
    folder.mkdir(parents=True)
    episode.to_parquet(folder / "episode.parquet")
    for c, cam in enumerate(CAMERAS):
        _write_frames(folder / cam, seed, T, c)
    layout.write_meta(raw, {"demo_id": demo, "embodiment": "robot", "task": "push_plate", "calibration": "calib_000",
                            "cameras": list(CAMERAS), "fps": float(FPS), "num_frames": T,
                            "scene": {"plate_xy": [0.5, -0.04 + 0.01 * seed]},
                            "robot": {"urdf": "example-robot-data:panda", "ee_frame": "panda_hand_tcp"}})


def _human_episode(tmp: Path, T: int = 23) -> EpisodeInput:
    T_tcp = panda_fk(_joint_path(T, 3))
    pos, R = T_tcp[:, :3, 3].copy(), T_tcp[:, :3, :3].copy()
    pos[8:11] = np.nan  # a hand-pose gap, as retargeting leaves them
    R[8:11] = np.nan
    closed = (np.arange(T) > 12).astype(float)
    traj = unified_table("push_plate-human-0007", "human", "push_plate", np.arange(T), np.arange(T) / FPS,
                         pos, R, closed, np.where(closed > 0, 0.03, 0.07))
    cams = {cam: _write_frames(tmp / "human" / cam, 9, T, c) for c, cam in enumerate(CAMERAS)}
    return EpisodeInput("push_plate-human-0007", "human", traj, cams, None,
                        {"demo_id": "push_plate-human-0007", "fps": float(FPS), "task": "push_plate",
                         "calibration": "calib_000", "hand": "right"})


@pytest.fixture()
def exported(tmp_path):
    raw = tmp_path / "raw"
    _robot_raw_demo(raw, "push_plate-robot-0000", 31, 0)
    _robot_raw_demo(raw, "push_plate-robot-0001", 27, 1)
    episodes, _, errors = pipeline_episodes("push_plate", raw)  # the adapter, without pipeline outputs
    assert errors == {} and [e.demo_id for e in episodes] == ["push_plate-robot-0000", "push_plate-robot-0001"]
    episodes.append(_human_episode(tmp_path))
    kstar = {("push_plate-human-0007", 0): 12, ("push_plate-human-0007", 4): 100, ("push_plate-human-0007", 15): 3}
    out = tmp_path / "lerobot" / "push_plate"
    summary = export_lerobot(episodes, out, task="push_plate", kstar=kstar, config=ExportConfig())
    return raw, episodes, kstar, out, summary


def test_export_layout_and_values(exported):
    raw, episodes, kstar, out, summary = exported
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS
    assert info["total_episodes"] == 3 and info["total_frames"] == 31 + 27 + 23 == summary.frames
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert info["features"][STATE]["names"] == Q_COLUMNS and info["features"][STATE]["shape"] == [7]
    cam = info["features"]["observation.images.cam0"]
    assert cam["dtype"] == "video" and cam["shape"] == [H, W, 3] and cam["info"]["video.codec"] == "av1"
    for rel in ("meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
                "data/chunk-000/file-000.parquet", "videos/observation.images.cam1/chunk-000/file-000.mp4"):
        assert (out / rel).is_file(), rel
    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats[STATE]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    assert stats[STATE]["count"] == [81] and np.array(stats["observation.images.cam0"]["mean"]).shape == (3, 1, 1)
    tasks = pd.read_parquet(out / "meta/tasks.parquet")
    assert list(tasks.index) == ["push_plate"] and list(tasks["task_index"]) == [0]

    ds = LeRobotDatasetFiles(out)
    eps = ds.episodes.sort_values("episode_index")
    assert list(eps["length"]) == [31, 27, 23]
    assert list(eps["dataset_from_index"]) == [0, 31, 58] and list(eps["dataset_to_index"]) == [31, 58, 81]
    assert list(eps["videos/observation.images.cam0/from_timestamp"]) == pytest.approx([0.0, 3.1, 5.8])
    assert "stats/observation.state/q99" in eps.columns and list(eps["tasks"].iloc[0]) == ["push_plate"]
    for i, ep in enumerate(episodes):
        rows = ds.episode_rows(i)
        q = ep.trajectory[Q_COLUMNS].to_numpy(np.float64).astype(np.float32)
        np.testing.assert_array_equal(ds.values(rows, STATE).astype(np.float32), q)
        np.testing.assert_array_equal(ds.values(rows, ACTION).astype(np.float32), np.concatenate([q[1:], q[-1:]]))
        np.testing.assert_allclose(rows["timestamp"], np.arange(len(q)) / FPS, atol=1e-6)
        assert set(rows["embodiment"]) == {ep.embodiment} and set(rows["demo_id"]) == {ep.demo_id}
        valid = np.isfinite(q).all(1) & np.isfinite(np.concatenate([q[1:], q[-1:]])).all(1)
        np.testing.assert_array_equal(rows["valid"].to_numpy(), valid)
        if ep.embodiment == "robot":
            np.testing.assert_allclose(ds.values(rows, JOINT_POS), ep.joint_pos, atol=1e-6)
            assert (rows["kstar"] == 0).all()
        else:
            assert np.isnan(ds.values(rows, JOINT_POS)).all()
            want = [kstar.get((ep.demo_id, f), -1) for f in range(len(q))]
            assert rows["kstar"].tolist() == want
        for c, cam in enumerate(CAMERAS):
            decoded = ds.episode_frames(i, f"observation.images.{cam}").astype(float)
            source = read_frames(Path(ep.cameras[cam])).astype(float)
            mse = ((decoded - source) ** 2).mean(axis=(1, 2, 3))
            shifted = ((decoded[1:] - source[:-1]) ** 2).mean(axis=(1, 2, 3))
            assert 10 * np.log10(255 ** 2 / mse.max()) > 28  # every frame decodes close to its source ...
            assert (mse[1:] < shifted).all()  # ... and not to its neighbour


def test_import_round_trip(exported, tmp_path):
    raw, episodes, _, out, _ = exported
    raw2 = tmp_path / "raw2"
    summary = import_lerobot(out, raw2)
    assert summary.imported == ["push_plate-robot-0000", "push_plate-robot-0001"] and summary.skipped == {}
    assert layout.list_demos(raw2, "human") == []
    for ep in episodes[:2]:
        meta = layout.read_meta(raw2, "robot", ep.demo_id)
        original = layout.read_meta(raw, "robot", ep.demo_id)
        assert (meta.num_frames, meta.fps, meta.cameras, meta.task, meta.calibration) == \
               (original.num_frames, original.fps, original.cameras, original.task, original.calibration)
        assert meta.raw["scene"] == original.raw["scene"]
        got, want = layout.read_robot_episode(raw2, ep.demo_id), layout.read_robot_episode(raw, ep.demo_id)
        assert len(got) == len(want)
        np.testing.assert_allclose(got[layout.ROBOT_JOINT_COLUMNS], want[layout.ROBOT_JOINT_COLUMNS], atol=1e-6)
        np.testing.assert_allclose(got["gripper_width"], want["gripper_width"], atol=1e-7)
        np.testing.assert_array_equal(got["gripper_command"], want["gripper_command"])
        np.testing.assert_allclose(got["timestamp"], want["timestamp"], atol=1e-6)
        # The imported demo goes through the pipeline's own reader: same TCP path as the original.
        traj_got = robot_trajectory(got, meta)
        traj_want = robot_trajectory(want, original)
        np.testing.assert_allclose(traj_got[Q_COLUMNS[:3]], traj_want[Q_COLUMNS[:3]], atol=1e-5)
        for c, cam in enumerate(CAMERAS):
            frames = read_frames(layout.demo_dir(raw2, "robot", ep.demo_id) / cam, num_frames=meta.num_frames)
            source = read_frames(Path(ep.cameras[cam])).astype(float)
            mse = ((frames.astype(float) - source) ** 2).mean()
            assert frames.shape == source.shape and 10 * np.log10(255 ** 2 / mse) > 22


def test_import_names_the_missing_feature(exported, tmp_path):
    _, _, _, out, _ = exported
    with pytest.raises(DataError) as err:
        import_lerobot(out, tmp_path / "x", ImportSpec(gripper_closed="observation.state:gripper_cmd"))
    assert err.value.field == "observation.state:gripper_cmd"
    info_path = out / "meta/info.json"
    info = json.loads(info_path.read_text())
    del info["features"][JOINT_POS]
    info_path.write_text(json.dumps(info))
    with pytest.raises(DataError) as err:
        import_lerobot(out, tmp_path / "x")
    assert err.value.field == JOINT_POS and "missing" in str(err.value)
    assert not (tmp_path / "x").exists()  # nothing written before the check


def test_export_refuses_bad_input(exported, tmp_path):
    _, episodes, _, out, _ = exported
    with pytest.raises(DataError, match="not empty"):
        export_lerobot(episodes, out, task="push_plate")
    odd = EpisodeInput(episodes[0].demo_id, "robot", episodes[0].trajectory, {"cam0": episodes[0].cameras["cam0"]},
                       episodes[0].joint_pos, episodes[0].meta)
    with pytest.raises(DataError) as err:
        export_lerobot([episodes[1], odd], tmp_path / "bad", task="push_plate")
    assert err.value.field == "cameras" and err.value.demo == episodes[0].demo_id
    slow = EpisodeInput(**{**episodes[0].__dict__, "meta": {**episodes[0].meta, "fps": 7.5}})
    with pytest.raises(DataError) as err:
        export_lerobot([slow], tmp_path / "bad", task="push_plate")
    assert err.value.field == "fps"
    assert not (tmp_path / "bad").exists()


def test_cli_export_and_import(tmp_path):
    from click.testing import CliRunner

    from pipeline.cli.interop_commands import export_group, import_group

    raw = tmp_path / "raw"
    _robot_raw_demo(raw, "push_plate-robot-0003", 12, 2)
    out = tmp_path / "ds"
    runner = CliRunner()
    result = runner.invoke(export_group, ["lerobot", "--task", "push_plate", "--out", str(out), "--raw", str(raw),
                                          "--outputs", str(tmp_path / "no-outputs")])
    assert result.exit_code == 0, result.output
    assert "1 episodes (1 robot, 0 human), 12 frames" in result.output
    result = runner.invoke(import_group, ["lerobot", str(out), "--out", str(tmp_path / "raw2")])
    assert result.exit_code == 0, result.output
    assert layout.list_demos(tmp_path / "raw2", "robot") == ["push_plate-robot-0003"]
    result = runner.invoke(import_group, ["lerobot", str(out), "--out", str(tmp_path / "raw3"),
                                          "--joints", "observation.arm_q"])
    assert result.exit_code != 0 and "field=observation.arm_q" in result.output
