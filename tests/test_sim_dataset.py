"""Generated data: the user format round-trips, keypoints match the truth, errors are clear."""

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.io.layout import list_demos, read_meta, read_rig, read_robot_episode
from pipeline.sim.cameras import DEFAULT_CAMERAS, project
from pipeline.sim.generate import GenerateConfig, GenerationError, generate


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    summary = generate(GenerateConfig(task="push_plate", robot_demos=1, human_demos=2, seed=3, out=out, workers=1,
                                      calibration_views=4), progress=False)
    return out, summary


def test_summary_and_layout(dataset):
    out, summary = dataset
    assert list(summary.kind).count("human") == 2 and list(summary.kind).count("robot") == 1
    assert list_demos(out / "raw", "human") == ["push_plate-human-0000", "push_plate-human-0001"]
    assert list_demos(out / "raw", "robot") == ["push_plate-robot-0000"]
    # Ground truth never lands in the raw tree.
    assert not list((out / "raw").rglob("feasibility.json"))
    assert not list((out / "raw").rglob("masks_*.npz"))
    session = out / "raw" / "calibration" / "calib_000"
    assert (session / "cam0" / "anchor.png").is_file() and (session / "session.json").is_file()


def test_meta_and_episode_round_trip(dataset):
    out, _ = dataset
    meta = read_meta(out / "raw", "human", "push_plate-human-0000")
    assert meta.task == "push_plate" and meta.cameras == ("cam0", "cam1") and meta.fps == 10.0
    episode = read_robot_episode(out / "raw", "push_plate-robot-0000")
    assert len(episode) == read_meta(out / "raw", "robot", "push_plate-robot-0000").num_frames
    assert episode["gripper_width"].between(0, 0.081).all()
    rig = read_rig(out / "truth" / "calibration" / "calib_000" / "rig.json")
    assert set(rig["cameras"]) == {"cam0", "cam1"}


def _read_keypoints(cam_dir):
    jsonl = cam_dir / "keypoints.jsonl"
    if jsonl.exists():
        rows = []
        for line in jsonl.read_text().splitlines():
            rec = json.loads(line)
            for hand in rec["hands"]:
                for j, (u, v, c) in enumerate(hand["keypoints"]):
                    rows.append((rec["frame"], rec["timestamp"], j, u, v, c))
        return pd.DataFrame(rows, columns=["frame", "timestamp", "joint", "u", "v", "confidence"])
    return pd.read_parquet(cam_dir / "keypoints.parquet")


@pytest.mark.parametrize("demo", ["push_plate-human-0000", "push_plate-human-0001"])
def test_written_keypoints_are_projections_of_true_3d_up_to_noise(dataset, demo):
    out, _ = dataset
    truth = pd.read_parquet(out / "truth" / "human" / demo / "keypoints3d.parquet")
    for cam in DEFAULT_CAMERAS:
        kp = _read_keypoints(out / "raw" / "human" / demo / cam.name)
        merged = kp.merge(truth, on=["frame", "joint"])
        uv, _ = project(merged[["x", "y", "z"]].to_numpy(), cam.intrinsics(), cam.T_cam_from_base())
        err = np.linalg.norm(merged[["u", "v"]].to_numpy() - uv, axis=1)
        visible = merged[f"visible_{cam.name}"].to_numpy() & (merged["confidence"].to_numpy() > 0.5)
        assert visible.mean() > 0.3  # the palm-up scoop hides many joints under the plate
        assert np.median(err[visible]) < 1.6  # 1 px Gaussian noise: median 1.18 px
        assert np.quantile(err[visible], 0.99) < 4.5
        assert (merged["confidence"].between(0, 1)).all()


def test_feasibility_truth_is_decided_by_replay(dataset):
    out, summary = dataset
    for demo in summary[summary.kind == "human"].demo_id:
        feas = json.loads((out / "truth" / "human" / demo / "feasibility.json").read_text())
        assert feas["feasible"] == feas["replay"]["success"]
        assert (feas["failure_reason"] is None) == feas["feasible"]


def test_generation_is_deterministic(dataset, tmp_path):
    out, _ = dataset
    generate(GenerateConfig(task="push_plate", robot_demos=0, human_demos=1, seed=3, out=tmp_path, workers=1,
                            render_video=False, calibration_views=2), progress=False)
    a = (out / "raw" / "human" / "push_plate-human-0000" / "cam0" / "keypoints.jsonl").read_text()
    b = (tmp_path / "raw" / "human" / "push_plate-human-0000" / "cam0" / "keypoints.jsonl").read_text()
    assert a == b


def test_errors_are_clear(dataset, tmp_path):
    out, _ = dataset
    with pytest.raises(GenerationError, match="already holds"):
        generate(GenerateConfig(task="push_plate", robot_demos=1, human_demos=0, seed=0, out=out), progress=False)
    with pytest.raises(GenerationError, match="must be >= 0"):
        generate(GenerateConfig(task="push_plate", robot_demos=-1, human_demos=0, seed=0, out=tmp_path),
                 progress=False)
    runner = CliRunner()
    res = runner.invoke(main, ["sim", "generate", "--task", "juggle", "--out", str(tmp_path)])
    assert res.exit_code != 0 and "unknown task 'juggle'" in res.output
    res = runner.invoke(main, ["sim", "generate", "--task", "push_plate", "--human-demos", "-2", "--out",
                               str(tmp_path)])
    assert res.exit_code != 0 and "must be >= 0" in res.output


def test_expert_check_cli_prints_success_rate_last():
    res = CliRunner().invoke(main, ["sim", "expert-check", "--task", "close_drawer", "--episodes", "2"])
    assert res.exit_code == 0, res.output
    assert res.output.strip().splitlines()[-1] == "success_rate=1.00"


def test_skip_existing_adds_only_missing_demos_and_they_match_a_fresh_run(tmp_path):
    base = dict(task="push_plate", robot_demos=0, seed=5, workers=1, calibration_views=4, render_video=False)
    generate(GenerateConfig(human_demos=1, out=tmp_path / "grow", **base), progress=False)
    first = tmp_path / "grow" / "raw" / "human" / "push_plate-human-0000" / "meta.json"
    stamp = first.stat().st_mtime_ns
    added = generate(GenerateConfig(human_demos=2, out=tmp_path / "grow", skip_existing=True, **base), progress=False)
    assert list(added.demo_id) == ["push_plate-human-0001"]  # only the missing index ran
    assert first.stat().st_mtime_ns == stamp
    generate(GenerateConfig(human_demos=2, out=tmp_path / "fresh", **base), progress=False)
    for d in ("push_plate-human-0000", "push_plate-human-0001"):
        grown = pd.read_parquet(tmp_path / "grow" / "truth" / "human" / d / "keypoints3d.parquet")
        fresh = pd.read_parquet(tmp_path / "fresh" / "truth" / "human" / d / "keypoints3d.parquet")
        pd.testing.assert_frame_equal(grown, fresh)
