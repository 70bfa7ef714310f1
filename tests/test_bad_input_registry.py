"""Bad input, registration and name classes: each raw folder is validated on its own; a bad one becomes a
problem that names the folder, the file, the field and the reason, and never stops the others."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import DataError
from builders import synthetic_rig as syn
from pipeline.io import layout, registry
from pipeline.io.names import check_name, child, name_problem

CAMS = syn.workspace_rig()


def _records(frames=6):
    rng = np.random.default_rng(0)
    R, wrist, aperture = syn.hand_track(frames, rng)
    return syn.observe_keypoints(CAMS, syn.hand_keypoints(R, wrist, aperture), noise_px=1.0, rng=rng)


def _session(raw: Path, name: str, T=None) -> None:
    T = np.diag([1.0, -1.0, -1.0, 1.0]) if T is None else np.asarray(T)
    T = T.copy()
    T[:3, 3] = [0.4, 0.05, 0.001]
    folder = raw / "calibration" / name
    folder.mkdir(parents=True)
    (folder / "session.json").write_text(json.dumps({
        "format_version": 1, "session": name,
        "cameras": {"cam0": {"width": 640, "height": 480}, "cam1": {"width": 640, "height": 480}},
        "board": {"type": "checkerboard", "inner_corners": [8, 5], "square_size_m": 0.03, "origin_square": "black"},
        "anchor": {"image": "anchor.png", "T_base_from_board": T.tolist()}}))


def _robot(raw: Path, demo: str) -> None:
    layout.write_meta(raw, {"demo_id": demo, "embodiment": "robot", "task": "push_plate", "calibration": "calib_000",
                            "cameras": ["cam0", "cam1"], "fps": 10.0, "num_frames": 6,
                            "robot": {"urdf": "example-robot-data:panda", "ee_frame": "panda_hand_tcp"}})
    (raw / "robot" / demo / "episode.parquet").write_bytes(b"not read at registration")


@pytest.mark.parametrize("name, reason", [
    ("demo-001\n", "white space"),
    ("demo 001", "white space"),
    ("demo..001", "'..'"),
    ("..", "'..'"),
    ("démo", "non-ASCII"),
    (".hidden", "start with a letter or digit"),
    ("a/b", "only letters"),
    ("", "empty"),
    ("x" * 129, "longer than 128"),
])
def test_name_rule_refuses_and_says_why(name, reason):
    assert reason in name_problem(name)
    with pytest.raises(DataError) as err:
        check_name(name, field="demo_id", path="/raw/human", demo=None)
    assert err.value.field == "demo_id" and reason in str(err.value)


def test_trailing_newline_never_becomes_a_path(tmp_path):
    assert name_problem("push_plate-human-0001") is None
    with pytest.raises(DataError):
        child(tmp_path, "push_plate-human-0001\n", field="demo_id")


@pytest.fixture()
def raw_tree(tmp_path):
    raw = tmp_path / "raw"
    outside = tmp_path / "outside"
    _session(raw, "calib_000")
    _session(raw, "calib_reflected", T=np.diag([1.0, 1.0, -1.0, 1.0]))  # det -1: a mirror image
    for demo in ("good-0000", "good-0001", "clash-0001", "nonutf8", "has-dangling", "reads-outside"):
        syn.write_human_demo(raw, demo, _records())
    _robot(raw, "robot-0000")
    _robot(raw, "clash-0001")
    syn.write_human_demo(raw, "demo-001", _records())
    (raw / "human" / "demo-001").rename(raw / "human" / "demo 001")  # name fails the rule: a space
    (raw / "human" / "demo-002\n").mkdir()  # trailing newline
    (raw / "human" / "démo").mkdir()
    meta = raw / "human" / "nonutf8" / "meta.json"
    meta.write_bytes(meta.read_bytes().replace(b'"hand": "right"', b'"hand": "r\xffight"'))
    os.symlink("/nonexistent/keypoints.jsonl", raw / "human" / "has-dangling" / "cam0" / "extra.jsonl")
    outside.mkdir()
    (outside / "secret.txt").write_text("outside the raw tree")
    target = raw / "human" / "reads-outside" / "cam1" / "keypoints.jsonl"
    target.unlink()
    os.symlink(outside / "secret.txt", target)
    syn.write_human_demo(outside, "linked-demo", _records())
    os.symlink(outside / "human" / "linked-demo", raw / "human" / "linked-demo")
    (raw / "human" / "incomplete").mkdir()
    return raw


def test_scan_reports_every_bad_folder_and_keeps_the_good_ones(raw_tree):
    scan = registry.scan_raw_tree(raw_tree)
    assert sorted(e.key for e in scan.entries) == ["calibration/calib_000", "human/good-0000", "human/good-0001",
                                                  "robot/robot-0000"]
    assert {e.task for e in scan.of_kind("human")} == {"push_plate"}
    problems = {(p.kind, p.name): p for p in scan.problems}
    expect = {
        ("human", ascii("demo 001")): ("name rule", None, "demo_id"),
        ("human", ascii("demo-002\n")): ("name rule", None, "demo_id"),
        ("human", ascii("démo")): ("non-ASCII", None, "demo_id"),
        ("human", ascii("nonutf8")): ("not UTF-8", "nonutf8/meta.json", "hand"),
        ("human", ascii("has-dangling")): ("dangling symbolic link", "cam0/extra.jsonl", None),
        ("human", ascii("reads-outside")): ("outside the raw tree", "cam1/keypoints.jsonl", None),
        ("human", ascii("linked-demo")): ("symbolic link", "human/linked-demo", None),
        ("human", ascii("clash-0001")): ("also used by a robot demo", "clash-0001/meta.json", "demo_id"),
        ("robot", ascii("clash-0001")): ("also used by a human demo", "clash-0001/meta.json", "demo_id"),
        ("calibration", ascii("calib_reflected")): ("reflection", "session.json", "anchor.T_base_from_board"),
        ("human", ascii("incomplete")): ("incomplete", "incomplete/meta.json", None),
    }
    assert set(problems) == set(expect)
    for key, (reason, file_end, field) in expect.items():
        p = problems[key]
        assert reason in p.reason, (key, p)
        if file_end is not None:
            assert p.file is not None and p.file.endswith(file_end), (key, p)
        assert p.field == field, (key, p)
        assert p.name in p.message and p.kind in p.message
    assert problems[("human", ascii("incomplete"))].pending
    assert not problems[("human", ascii("nonutf8"))].pending
    # The problem names are printable: ascii() escapes the newline and the accent.
    assert all("\n" not in p.message for p in scan.problems)


def test_one_folder_changing_does_not_touch_the_others_hash(raw_tree):
    before = {e.key: e.content_hash for e in registry.scan_raw_tree(raw_tree).entries}
    (raw_tree / "human" / "good-0001" / "cam0" / "keypoints.jsonl").write_text("{}\n")
    known = {e.key: (e.fingerprint, e.content_hash) for e in registry.scan_raw_tree(raw_tree).entries}
    after = {k: v[1] for k, v in known.items()}
    assert after["human/good-0000"] == before["human/good-0000"]
    assert after["human/good-0001"] != before["human/good-0001"]
    again = {e.key: e.content_hash for e in registry.scan_raw_tree(raw_tree, known=known).entries}
    assert again == after


def test_content_hash_is_the_registration_hash_and_skips_hidden_temp_files(raw_tree):
    folder = raw_tree / "human" / "good-0000"
    digest = hashlib.sha256()  # the registration formula: relative path, NUL, SHA-256 of the bytes
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest.update(path.relative_to(folder).as_posix().encode() + b"\0")
        digest.update(hashlib.sha256(path.read_bytes()).digest())
    assert registry.content_hash(folder, raw_tree) == digest.hexdigest()[:16]
    (folder / ".meta.json.1234.tmp").write_bytes(b"")  # a temp file left by a killed atomic write
    assert registry.content_hash(folder, raw_tree) == digest.hexdigest()[:16]


def test_content_hash_refuses_links_out_of_the_raw_tree(raw_tree):
    with pytest.raises(DataError) as err:
        registry.content_hash(raw_tree / "human" / "reads-outside", raw_tree, demo="reads-outside")
    assert err.value.demo == "reads-outside" and "outside the raw tree" in str(err.value)
    assert err.value.path.endswith("cam1/keypoints.jsonl")
    # A link that stays inside the raw tree is followed (and hashed like the file it points to).
    inner = raw_tree / "human" / "good-0001" / "cam0" / "copy.jsonl"
    os.symlink(raw_tree / "human" / "good-0000" / "cam0" / "keypoints.jsonl", inner)
    files = registry.folder_files(raw_tree / "human" / "good-0001", raw_tree)
    assert inner in files


def _meta_edit(raw: Path, kind: str, demo: str, **changes) -> None:
    path = raw / kind / demo / "meta.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


@pytest.fixture()
def promise_tree(tmp_path):
    """Demos whose meta.json promises what the tree does not hold, beside valid ones."""
    raw = tmp_path / "raw"
    _session(raw, "calib_000")
    _session(raw, "calib_reflected", T=np.diag([1.0, 1.0, -1.0, 1.0]))
    for demo in ("good-0000", "task-0001", "session-0002", "refused-session-0003", "no-cam1-0004",
                 "no-keypoints-0005", "half-video-0006", "clash-0007"):
        syn.write_human_demo(raw, demo, _records())
    _meta_edit(raw, "human", "task-0001", task="stack_towers")
    _meta_edit(raw, "human", "session-0002", calibration="calib_999")
    _meta_edit(raw, "human", "refused-session-0003", calibration="calib_reflected")
    for path in sorted((raw / "human" / "no-cam1-0004" / "cam1").iterdir()):
        path.unlink()
    (raw / "human" / "no-cam1-0004" / "cam1").rmdir()
    (raw / "human" / "no-keypoints-0005" / "cam1" / "keypoints.jsonl").unlink()
    (raw / "human" / "half-video-0006" / "cam0" / "video.mp4").write_bytes(b"a video in one camera only")
    _robot(raw, "robot-0000")
    _robot(raw, "no-episode-0001")
    (raw / "robot" / "no-episode-0001" / "episode.parquet").unlink()
    _robot(raw, "clash-0007")
    return raw


PROMISES = {  # (kind, demo): (words of the reason, end of the file, field)
    ("human", "task-0001"): ("unknown task 'stack_towers'", "task-0001/meta.json", "task"),
    ("human", "session-0002"): ("unknown calibration session 'calib_999'", "session-0002/meta.json", "calibration"),
    ("human", "refused-session-0003"): ("calibration session 'calib_reflected' is refused",
                                        "refused-session-0003/meta.json", "calibration"),
    ("human", "no-cam1-0004"): ("camera 'cam1' listed in meta.json has no folder", "no-cam1-0004/cam1", "cameras"),
    ("human", "no-keypoints-0005"): ("neither keypoints.jsonl nor keypoints.parquet",
                                     "no-keypoints-0005/cam1/keypoints.jsonl", "cameras"),
    ("human", "half-video-0006"): ("camera 'cam1' has no video.mp4 or frames/ while cam0 has one",
                                   "half-video-0006/cam1/video.mp4", "cameras"),
    ("robot", "no-episode-0001"): ("episode.parquet is missing", "no-episode-0001/episode.parquet", "episode"),
    ("human", "clash-0007"): ("also used by a robot demo", "clash-0007/meta.json", "demo_id"),
    ("robot", "clash-0007"): ("also used by a human demo", "clash-0007/meta.json", "demo_id"),
}


def test_registration_refuses_what_meta_json_promises_but_the_tree_lacks(promise_tree):
    """An unknown task, a calibration session without a folder (or a refused one), a camera without its folder,
    keypoints or video, a robot demo without its episode: each refused with demo, file and field, in the one
    format every refusal shares; the valid demos beside them are registered."""
    scan = registry.scan_raw_tree(promise_tree)
    assert sorted(e.key for e in scan.entries) == ["calibration/calib_000", "human/good-0000", "robot/robot-0000"]
    problems = {(p.kind, p.demo): p for p in scan.problems if p.demo is not None}
    assert set(problems) == set(PROMISES)
    for key, (reason, file_end, field) in PROMISES.items():
        p = problems[key]
        assert reason in p.reason and p.file.endswith(file_end) and p.field == field, (key, p)
        assert f"demo={key[1]}" in p.message and f"file={p.file}" in p.message and f"field={field}" in p.message
        assert not p.pending
    # The same rules, asked about a few demos at a time (what the fan-in asks before it trains on a demo).
    some = registry.scan_demos(promise_tree, [("human", "good-0000"), *PROMISES])
    assert isinstance(some[("human", "good-0000")], registry.RawEntry)
    assert {key: (r.reason, r.file, r.field) for key, r in some.items() if key in PROMISES} == \
        {key: (problems[key].reason, problems[key].file, problems[key].field) for key in PROMISES}


def test_a_folder_name_refusal_names_the_folder_as_its_file(raw_tree):
    problem = next(p for p in registry.scan_raw_tree(raw_tree).problems if p.name == ascii("demo-002\n"))
    assert problem.field == "demo_id" and problem.file.endswith("human/demo-002\\n") and "\n" not in problem.message
