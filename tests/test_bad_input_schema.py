"""Bad input, schema class: every malformed column or metadata field gets a DataError naming the file,
the demo and the field (never a raw ValueError / OverflowError / TypeError / UnicodeDecodeError)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from pipeline.errors import DataError
from pipeline.geometry import keypoints as kpm
from builders import synthetic_rig as syn
from pipeline.io import layout
from pipeline.sim.robot_model import HOME_Q, arm_limits

CAMS = syn.workspace_rig()
SIZES = {n: (c.width, c.height) for n, c in CAMS.items()}
ROBOT_DEMO = "push_plate-robot-0007"
HUMAN_DEMO = "push_plate-human-0007"
FRAMES = 12


def _robot_demo(raw, episode: pd.DataFrame | None = None, num_frames: int = FRAMES, demo: str = ROBOT_DEMO):
    layout.write_meta(raw, {"demo_id": demo, "embodiment": "robot", "task": "push_plate", "calibration": "calib_000",
                            "cameras": ["cam0", "cam1"], "fps": 10.0, "num_frames": num_frames,
                            "robot": {"urdf": "example-robot-data:panda", "ee_frame": "panda_hand_tcp"}})
    if episode is None:
        episode = _episode()
    episode.to_parquet(raw / "robot" / demo / "episode.parquet", index=False)
    return raw / "robot" / demo / "episode.parquet"


def _episode(n: int = FRAMES) -> pd.DataFrame:
    data = {"frame": np.arange(n, dtype=np.int32), "timestamp": np.arange(n) / 10.0}
    for i in range(7):
        data[f"joint_pos_{i}"] = np.full(n, HOME_Q[i]) + 0.01 * np.sin(np.arange(n) + i)
    data["gripper_width"] = np.full(n, 0.08)
    data["gripper_command"] = np.zeros(n, dtype=np.int8)
    return pd.DataFrame(data)


def _expect(call, *, path_end: str, demo: str, field: str, match: str | None = None) -> DataError:
    with pytest.raises(DataError) as err:
        call()
    assert err.value.path is not None and err.value.path.endswith(path_end), err.value
    assert err.value.demo == demo, err.value
    assert err.value.field == field, err.value
    if match:
        assert match in str(err.value), err.value
    return err.value


def test_valid_robot_episode_is_read(tmp_path):
    _robot_demo(tmp_path)
    assert len(layout.read_robot_episode(tmp_path, ROBOT_DEMO)) == FRAMES


@pytest.mark.parametrize("column, value, match", [
    ("joint_pos_2", "0.25", "numeric string"),  # a number written as text is refused, not coerced
    ("joint_pos_2", "abc", "non-numeric string"),
    ("timestamp", "0.1", "numeric string"),
    ("gripper_width", "wide", "non-numeric string"),
    ("frame", "3", "numeric string"),
])
def test_robot_strings_in_numeric_columns(tmp_path, column, value, match):
    episode = _episode()
    episode[column] = episode[column].astype(object)
    episode.loc[3, column] = value
    episode[column] = episode[column].astype(str)
    _robot_demo(tmp_path, episode)
    _expect(lambda: layout.read_robot_episode(tmp_path, ROBOT_DEMO), path_end="episode.parquet", demo=ROBOT_DEMO,
            field=column, match=match)


def test_robot_frame_index_beyond_int32_and_float_frames(tmp_path):
    episode = _episode()
    episode["frame"] = episode["frame"].astype(np.int64)
    episode.loc[FRAMES - 1, "frame"] = 2 ** 40
    _robot_demo(tmp_path, episode, num_frames=FRAMES)
    _expect(lambda: layout.read_robot_episode(tmp_path, ROBOT_DEMO), path_end="episode.parquet", demo=ROBOT_DEMO,
            field="frame", match="int32")
    episode = _episode()
    episode["frame"] = episode["frame"].astype(float)
    episode.loc[FRAMES - 1, "frame"] = float(2 ** 70)
    _robot_demo(tmp_path, episode)
    _expect(lambda: layout.read_robot_episode(tmp_path, ROBOT_DEMO), path_end="episode.parquet", demo=ROBOT_DEMO,
            field="frame", match="integer")


def test_robot_duplicate_frames(tmp_path):
    episode = _episode()
    episode.loc[5, "frame"] = 4
    _robot_demo(tmp_path, episode)
    _expect(lambda: layout.read_robot_episode(tmp_path, ROBOT_DEMO), path_end="episode.parquet", demo=ROBOT_DEMO,
            field="frame", match="duplicate frame 4")


def test_robot_num_frames_smaller_than_the_episode(tmp_path):
    _robot_demo(tmp_path, _episode(FRAMES), num_frames=FRAMES - 3)
    _expect(lambda: layout.read_robot_episode(tmp_path, ROBOT_DEMO), path_end="episode.parquet", demo=ROBOT_DEMO,
            field="frame", match="num_frames=9")


@pytest.mark.parametrize("joint, value", [(3, 5e8), (0, -3.5), (6, 0.0)])
def test_robot_joint_positions_outside_the_urdf_limits(tmp_path, joint, value):
    limits = arm_limits()
    if value == 0.0:  # joint 7's upper limit plus more than the tolerance
        value = float(limits.upper[joint]) + 0.05
    episode = _episode()
    episode.loc[7, f"joint_pos_{joint}"] = value
    _robot_demo(tmp_path, episode)
    err = _expect(lambda: layout.read_robot_episode(tmp_path, ROBOT_DEMO), path_end="episode.parquet",
                  demo=ROBOT_DEMO, field=f"joint_pos_{joint}", match="URDF limits")
    assert "row 7" in str(err)


def test_robot_joint_position_just_inside_the_tolerance_is_accepted(tmp_path):
    episode = _episode()
    episode.loc[2, "joint_pos_3"] = float(arm_limits().upper[3]) + 0.5 * layout.JOINT_LIMIT_TOLERANCE_RAD
    _robot_demo(tmp_path, episode)
    assert len(layout.read_robot_episode(tmp_path, ROBOT_DEMO)) == FRAMES


def test_robot_gripper_command_must_be_0_or_1(tmp_path):
    episode = _episode()
    episode.loc[1, "gripper_command"] = 3
    _robot_demo(tmp_path, episode)
    _expect(lambda: layout.read_robot_episode(tmp_path, ROBOT_DEMO), path_end="episode.parquet", demo=ROBOT_DEMO,
            field="gripper_command")


def test_meta_not_utf8_and_wrong_types(tmp_path):
    path = _robot_demo(tmp_path).parent / "meta.json"
    good = json.loads(path.read_text())
    path.write_bytes(json.dumps({**good, "task": "push_plate"}).encode().replace(b"push_plate", b"push_\xe9plate"))
    _expect(lambda: layout.read_meta(tmp_path, "robot", ROBOT_DEMO), path_end="meta.json", demo=ROBOT_DEMO,
            field="demo_id", match="not UTF-8")  # the first bad byte: in the demo id
    path.write_text(json.dumps({**good, "num_frames": "12"}))
    _expect(lambda: layout.read_meta(tmp_path, "robot", ROBOT_DEMO), path_end="meta.json", demo=ROBOT_DEMO,
            field="num_frames", match="wrong type str")
    path.write_text(json.dumps({**good, "fps": float("inf")}))
    _expect(lambda: layout.read_meta(tmp_path, "robot", ROBOT_DEMO), path_end="meta.json", demo=ROBOT_DEMO,
            field="fps", match="invalid JSON")
    path.write_text(json.dumps({**good, "scene": [0.5, 0.0]}))
    _expect(lambda: layout.read_meta(tmp_path, "robot", ROBOT_DEMO), path_end="meta.json", demo=ROBOT_DEMO,
            field="scene")


# --- Keypoint files ---------------------------------------------------------------------------------

def _records(frames=FRAMES):
    rng = np.random.default_rng(0)
    R, wrist, aperture = syn.hand_track(frames, rng)
    return syn.observe_keypoints(CAMS, syn.hand_keypoints(R, wrist, aperture), noise_px=1.0, rng=rng)


def _jsonl_case(tmp_path, edit):
    recs = _records()
    syn.write_human_demo(tmp_path, HUMAN_DEMO, recs)
    path = tmp_path / "human" / HUMAN_DEMO / "cam1" / "keypoints.jsonl"
    lines = path.read_text().splitlines()
    rec = json.loads(lines[4])
    edit(rec)
    lines[4] = json.dumps(rec)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("edit, field, match", [
    (lambda r: r["hands"][0]["keypoints"][3].__setitem__(0, "101.5"), "hands.keypoints", "not a JSON number"),
    (lambda r: r["hands"][0]["keypoints"][3].__setitem__(2, "high"), "hands.keypoints", "not a JSON number"),
    (lambda r: r.__setitem__("frame", 2 ** 70), "frame", "int32"),
    (lambda r: r.__setitem__("frame", 3), "frame", "duplicate frame 3"),
    (lambda r: r.__setitem__("timestamp", "0.4"), "timestamp", "finite number"),
    (lambda r: r["hands"][0].__setitem__("is_right", "yes"), "hands.is_right", "true or false"),
])
def test_keypoints_jsonl_bad_values(tmp_path, edit, field, match):
    _jsonl_case(tmp_path, edit)
    _expect(lambda: kpm.ingest_demo(tmp_path, HUMAN_DEMO, SIZES), path_end="cam1/keypoints.jsonl", demo=HUMAN_DEMO,
            field=field, match=match)


def _parquet_case(tmp_path, edit):
    syn.write_human_demo(tmp_path, HUMAN_DEMO, _records(), form="parquet")
    path = tmp_path / "human" / HUMAN_DEMO / "cam0" / "keypoints.parquet"
    table = edit(pd.read_parquet(path))
    table.to_parquet(path, index=False)


def _as_text(col, value):
    def edit(t):
        t[col] = t[col].astype(object)
        t.loc[30, col] = value
        t[col] = t[col].astype(str)
        return t
    return edit


@pytest.mark.parametrize("edit, field, match", [
    (_as_text("u", "100.5"), "u", "numeric string"),
    (_as_text("confidence", "n/a"), "confidence", "non-numeric string"),
    (_as_text("frame", "2"), "frame", "numeric string"),
    (lambda t: t.assign(frame=t["frame"].astype(np.int64).where(t["frame"] != 5, 2 ** 40)), "frame", "int32"),
    (lambda t: pd.concat([t, t[t["frame"] == 5]], ignore_index=True), "frame", "duplicate frame 5"),
    (lambda t: t.assign(frame=t["frame"].astype(float)), "frame", "integer"),
])
def test_keypoints_parquet_bad_values(tmp_path, edit, field, match):
    _parquet_case(tmp_path, edit)
    _expect(lambda: kpm.ingest_demo(tmp_path, HUMAN_DEMO, SIZES), path_end="cam0/keypoints.parquet",
            demo=HUMAN_DEMO, field=field, match=match)


def test_keypoints_num_frames_smaller_than_the_data(tmp_path):
    syn.write_human_demo(tmp_path, HUMAN_DEMO, _records())
    path = tmp_path / "human" / HUMAN_DEMO / "meta.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "num_frames": FRAMES - 2}))
    _expect(lambda: kpm.ingest_demo(tmp_path, HUMAN_DEMO, SIZES), path_end="keypoints.jsonl", demo=HUMAN_DEMO,
            field="frame")
