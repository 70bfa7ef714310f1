"""Keypoint ingestion: both file forms, validation errors, camera synchronization."""

from __future__ import annotations

import json
import re

import numpy as np
import pandas as pd
import pytest

from pipeline.errors import DataError
from pipeline.geometry import keypoints as kpm
from builders import synthetic_rig as syn
from pipeline.schema import KEYPOINT_COLUMNS

CAMS = syn.workspace_rig()
SIZES = {n: (c.width, c.height) for n, c in CAMS.items()}


def _records(seed=0, frames=12, **kw):
    rng = np.random.default_rng(seed)
    R, wrist, aperture = syn.hand_track(frames, rng)
    return syn.observe_keypoints(CAMS, syn.hand_keypoints(R, wrist, aperture), noise_px=1.0, rng=rng, **kw)


def _ingest(raw, demo, records, form="jsonl"):
    syn.write_human_demo(raw, demo, records, form=form)
    return kpm.ingest_demo(raw, demo, SIZES)


def test_jsonl_and_parquet_give_the_same_long_table(tmp_path):
    recs = _records()
    a = _ingest(tmp_path, "demo-a", recs, "jsonl")
    b = _ingest(tmp_path, "demo-b", recs, "parquet")
    assert list(a.columns) == KEYPOINT_COLUMNS
    assert len(a) == 2 * 12 * 21
    pd.testing.assert_frame_equal(a.drop(columns="demo"), b.drop(columns="demo"), check_dtype=False, atol=1e-3)
    assert set(a["demo"]) == {"demo-a"}


def test_frames_without_hand_and_low_confidence_are_kept(tmp_path):
    recs = _records()
    recs["cam1"][4]["hands"] = []
    recs["cam0"][5]["hands"][0]["keypoints"][8][2] = 0.0  # one joint the detector could not place
    table = _ingest(tmp_path, "demo", recs)
    assert not ((table["camera"] == "cam1") & (table["frame"] == 4)).any()
    row = table[(table["camera"] == "cam0") & (table["frame"] == 5) & (table["joint"] == 8)]
    assert float(row["confidence"].iloc[0]) == 0.0


@pytest.mark.parametrize("break_it, field", [
    (lambda r: r["cam1"][3]["hands"][0]["keypoints"][2].__setitem__(0, float("nan")), "u"),
    (lambda r: r["cam1"][3]["hands"][0]["keypoints"][2].__setitem__(1, 9999.0), "v"),
    (lambda r: r["cam1"][3]["hands"][0]["keypoints"].pop(), "joint"),
    (lambda r: r["cam1"][3]["hands"].append(r["cam1"][3]["hands"][0]), "hands"),
    (lambda r: r["cam1"][3]["hands"][0]["keypoints"][0].__setitem__(2, 1.5), "confidence"),
    (lambda r: r["cam1"][3].__setitem__("frame", 1), "frame"),
    (lambda r: r["cam1"][3].__setitem__("timestamp", 0.0), "timestamp"),
])
def test_bad_jsonl_names_file_demo_and_field(tmp_path, break_it, field):
    recs = _records()
    break_it(recs)
    with pytest.raises(DataError) as err:
        _ingest(tmp_path, "bad-demo", recs)
    assert err.value.field == field
    assert err.value.demo == "bad-demo"
    assert err.value.path.endswith("cam1/keypoints.jsonl")


@pytest.mark.parametrize("form", ["jsonl", "parquet"])
def test_bad_parquet_and_two_hands(tmp_path, form):
    recs = _records()
    hand = dict(recs["cam0"][2]["hands"][0])
    recs["cam0"][2]["hands"].append(hand)
    if form == "jsonl":
        with pytest.raises(DataError, match="hands"):
            _ingest(tmp_path, "two-hands", recs, form)
        return
    with pytest.raises(DataError) as err:
        _ingest(tmp_path, "two-hands", recs, form)
    assert err.value.field == "hand" and err.value.path.endswith("keypoints.parquet")


def test_parquet_wrong_joint_count(tmp_path):
    recs = _records()
    syn.write_human_demo(tmp_path, "demo", recs, form="parquet")
    path = tmp_path / "human/demo/cam0/keypoints.parquet"
    table = pd.read_parquet(path)
    table[~((table["frame"] == 6) & (table["joint"] == 20))].to_parquet(path)
    with pytest.raises(DataError) as err:
        kpm.ingest_demo(tmp_path, "demo", SIZES)
    assert err.value.field == "joint" and "frame 6" in str(err.value)


def test_missing_camera_file_and_empty_demo(tmp_path):
    recs = _records()
    syn.write_human_demo(tmp_path, "demo", recs)
    (tmp_path / "human/demo/cam1/keypoints.jsonl").unlink()
    with pytest.raises(DataError) as err:
        kpm.ingest_demo(tmp_path, "demo", SIZES)
    assert err.value.field == "cameras.cam1" and err.value.demo == "demo"
    for r in recs["cam0"]:
        r["hands"] = []
    with pytest.raises(DataError) as err:
        _ingest(tmp_path, "empty", recs)
    assert err.value.demo == "empty" and err.value.field == "hands"


def test_unsynchronized_cameras_are_refused_with_the_offset(tmp_path):
    recs = _records(clock_offsets={"cam1": 0.03})
    with pytest.raises(DataError) as err:
        _ingest(tmp_path, "late-cam", recs)
    measured = float(re.search(r"offset (-?[0-9.]+) ms", str(err.value)).group(1))
    assert abs(measured - 30.0) < 2.0 and err.value.field == "timestamp"
    # A small offset inside the tolerance is accepted and frames are paired.
    table = _ingest(tmp_path, "ok-cam", _records(clock_offsets={"cam1": 0.002}))
    assert table.groupby("camera")["frame"].nunique().to_dict() == {"cam0": 12, "cam1": 12}


def test_one_bad_demo_does_not_affect_another(tmp_path):
    good, bad = _records(seed=1), _records(seed=2)
    bad["cam0"][0]["hands"][0]["keypoints"][0][0] = float("inf")
    syn.write_human_demo(tmp_path, "good", good)
    syn.write_human_demo(tmp_path, "bad", bad)
    results = {}
    for demo in ("bad", "good"):
        try:
            results[demo] = len(kpm.ingest_demo(tmp_path, demo, SIZES))
        except DataError as exc:
            results[demo] = exc.field
    assert results == {"bad": "u", "good": 2 * 12 * 21}


def test_jsonl_is_read_line_by_line(tmp_path):
    recs = _records(frames=3)
    syn.write_human_demo(tmp_path, "demo", recs)
    path = tmp_path / "human/demo/cam0/keypoints.jsonl"
    path.write_text(path.read_text() + "{not json\n")
    with pytest.raises(DataError, match="line 4"):
        kpm.ingest_demo(tmp_path, "demo", SIZES)
    json.loads(path.read_text().splitlines()[0])
