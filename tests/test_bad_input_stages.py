"""Bad input, per-demo stages: every stage of pipeline.process, driven with malformed demos that pass the readers
one by one (one frame, no hand, a corrupt or short video, a frozen or degenerate episode, an unknown task), either
gives its output or raises a DataError naming the demo -- never a raw ValueError, IndexError or cv2.error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from builders import sample
from pipeline import process
from pipeline.config import load_config
from pipeline.errors import DataError
from pipeline.io import layout

CFG = load_config("ci")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    raw = tmp_path_factory.mktemp("stages") / "raw"
    cams = sample.write_calibration(raw)
    rig = process.calibrate(raw, sample.SESSION, CFG)[0].rig
    return raw, cams, rig


def _human(raw, cams, demo, num_frames=12, seed=0):
    sample.write_human(raw, demo, cams, seed=seed, num_frames=num_frames)
    return raw / "human" / demo


def _rewrite_keypoints(folder: Path, edit) -> None:
    for cam in ("cam0", "cam1"):
        path = folder / cam / "keypoints.jsonl"
        records = [json.loads(line) for line in path.read_text().splitlines()]
        path.write_text("".join(json.dumps(r) + "\n" for r in edit(records)))


def _video(folder: Path, payload: bytes | None = None, frames: int | None = None, size=(320, 240)) -> None:
    """A video per camera: `payload` bytes as video.mp4, or `frames` black PNG frames."""
    import cv2

    for cam in ("cam0", "cam1"):
        (folder / cam).mkdir(parents=True, exist_ok=True)
        if payload is not None:
            (folder / cam / "video.mp4").write_bytes(payload)
        else:
            (folder / cam / "frames").mkdir(parents=True, exist_ok=True)
            for i in range(frames or 0):
                cv2.imwrite(str(folder / cam / "frames" / f"{i:06d}.png"), np.zeros((size[1], size[0], 3), np.uint8))


def _human_cases(raw, cams):
    cases = {}
    cases["one_frame"] = _human(raw, cams, "push_plate-human-0001", num_frames=1)
    folder = _human(raw, cams, "push_plate-human-0002")
    _rewrite_keypoints(folder, lambda recs: [{**r, "hands": []} for r in recs])
    cases["no_hand_ever"] = folder
    folder = _human(raw, cams, "push_plate-human-0003")
    _rewrite_keypoints(folder, lambda recs: [r if r["frame"] in (0, 11) else {**r, "hands": []} for r in recs])
    cases["hand_in_two_frames"] = folder
    folder = _human(raw, cams, "push_plate-human-0004")
    _video(folder, payload=b"\x00\x00\x00\x18ftypmp42 not a video at all")
    cases["corrupt_video"] = folder
    folder = _human(raw, cams, "push_plate-human-0005")
    _video(folder, frames=3)
    cases["video_shorter_than_num_frames"] = folder
    folder = _human(raw, cams, "push_plate-human-0006")
    _video(folder, frames=12, size=(64, 48))
    cases["video_of_the_wrong_size"] = folder
    folder = _human(raw, cams, "push_plate-human-0007")
    meta = json.loads((folder / "meta.json").read_text())
    (folder / "meta.json").write_text(json.dumps({**meta, "task": "stack_towers"}))
    cases["unknown_task"] = folder
    folder = _human(raw, cams, "push_plate-human-0008")
    (folder / "meta.json").write_text(json.dumps({**json.loads((folder / "meta.json").read_text()),
                                                  "scene": {"plate_xy": [float("nan"), 0.0]}}).replace("NaN", "1e999"))
    cases["scene_overflow"] = folder
    return cases


def _run_human(raw, demo, rig):
    """Every human stage in order, as the assets run them; stops at the first DataError (its step fails)."""
    meta = layout.read_meta(raw, "human", demo)
    keypoints, coverage = process.ingest_keypoints(raw, meta, rig, CFG)
    points = process.triangulate_keypoints(keypoints, meta, rig, CFG)
    trajectory, jumps = process.retarget(points, meta, CFG)
    feasibility = process.replay_feasibility(trajectory, meta, CFG)
    observations, _ = process.perceive_objects(raw, meta, rig, trajectory, CFG)
    state = observations.object_state if observations is not None else None
    checks = process.human_checks(raw, meta, keypoints, trajectory, state, CFG)
    return process.demo_verdict(meta, "h", checks, feasibility, state)


def test_every_human_stage_raises_only_data_errors(world):
    raw, cams, rig = world
    outcomes = {}
    for case, folder in _human_cases(raw, cams).items():
        try:
            verdict = _run_human(raw, folder.name, rig)
            outcomes[case] = ("verdict", bool(verdict["usable"].iloc[0]), str(verdict["reason"].iloc[0]))
        except DataError as exc:
            assert exc.demo == folder.name, (case, exc)
            outcomes[case] = ("DataError", str(exc))
        except Exception as exc:  # noqa: BLE001 -- the point of the test
            pytest.fail(f"{case}: {type(exc).__name__} escaped a stage: {exc}")
    # The malformed demos that reach a verdict are not usable, and say why.
    for case in ("one_frame", "no_hand_ever", "hand_in_two_frames"):
        kind, *rest = outcomes[case]
        assert kind == "DataError" or (rest[0] is False and rest[1]), (case, outcomes[case])
    assert outcomes["unknown_task"][0] == "DataError" and "field=task" in outcomes["unknown_task"][1]
    for case in ("corrupt_video", "video_shorter_than_num_frames", "video_of_the_wrong_size"):
        assert outcomes[case][0] == "DataError", (case, outcomes[case])


def _robot(raw, demo, num_frames=12, edit=None):
    sample.write_robot(raw, demo, seed=3, num_frames=num_frames)
    if edit is not None:
        path = raw / "robot" / demo / "episode.parquet"
        edit(pd.read_parquet(path)).to_parquet(path, index=False)
    return raw / "robot" / demo


def _run_robot(raw, demo, rig):
    meta = layout.read_meta(raw, "robot", demo)
    trajectory, _ = process.unify_robot(raw, meta, CFG)
    observations, _ = process.perceive_objects(raw, meta, rig, trajectory, CFG)
    state = observations.object_state if observations is not None else None
    return process.demo_verdict(meta, "h", process.robot_checks(raw, meta, trajectory, state, CFG), None, state)


def test_every_robot_stage_raises_only_data_errors(world):
    raw, _, rig = world
    no_ee = [f"ee_{k}_{a}" for k, axes in (("pos", "xyz"), ("quat", "wxyz")) for a in axes]
    cases = {
        "one_frame": _robot(raw, "push_plate-robot-0001", num_frames=1),
        "zero_quaternion": _robot(raw, "push_plate-robot-0002", edit=lambda e: e.assign(
            ee_quat_w=0.0, ee_quat_x=0.0, ee_quat_y=0.0, ee_quat_z=0.0)),
        "fk_only_one_frame": _robot(raw, "push_plate-robot-0003", num_frames=1, edit=lambda e: e.drop(columns=no_ee)),
    }
    folder = _robot(raw, "push_plate-robot-0004")
    _video(folder, payload=b"garbage")
    cases["corrupt_video"] = folder
    outcomes = {}
    for case, folder in cases.items():
        try:
            verdict = _run_robot(raw, folder.name, rig)
            outcomes[case] = ("verdict", bool(verdict["usable"].iloc[0]), str(verdict["reason"].iloc[0]))
        except DataError as exc:
            assert exc.demo == folder.name, (case, exc)
            outcomes[case] = ("DataError", str(exc))
        except Exception as exc:  # noqa: BLE001
            pytest.fail(f"{case}: {type(exc).__name__} escaped a stage: {exc}")
    assert outcomes["one_frame"][:2] == ("verdict", False) and "too few frames" in outcomes["one_frame"][2]
    assert outcomes["corrupt_video"][0] == "DataError"
