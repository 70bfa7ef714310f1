"""`xdiff view`: the Rerun recording is readable with Rerun's own reader and holds the expected entities."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.geometry.retarget import panda_fk, unified_table
from pipeline.geometry.rig import Rig
from builders.synthetic_rig import hand_track, hand_keypoints, two_camera_rig
from pipeline.interop.rerun_view import DemoView, RolloutStep, entity_paths, write_demo_recording
from pipeline.interop.rerun_view import write_rollout_recording
from pipeline.perception.segmentation import Segmentation

pytest.importorskip("rerun")
T = 12


class _SquareSegmenter:
    """Two objects: the bright and the dark half of the frame (enough to exercise masks and object points)."""

    objects = ("plate", "fork")

    def segment(self, rgb: np.ndarray) -> Segmentation:
        labels = np.zeros(rgb.shape[:2], np.uint8)
        labels[100:140, 100:160] = 1
        labels[60:90, 200:240] = 2
        return Segmentation.from_label_map(labels, self.objects)


def _view() -> DemoView:
    rig = Rig("calib_000", two_camera_rig())
    R, wrist, aperture = hand_track(T, np.random.default_rng(0))
    points3d = hand_keypoints(R, wrist, aperture)
    rows_3d, rows_2d = [], []
    for t in range(T):
        for j in range(21):
            rows_3d.append(("d", t, t / 10, j, *points3d[t, j], 0.5, 2, "measured"))
        for name, cam in rig.cameras.items():
            uv = cam.project(points3d[t])
            for j in range(21):
                rows_2d.append(("d", name, t, t / 10, j, uv[j, 0], uv[j, 1], 0.9))
    points = pd.DataFrame(rows_3d, columns=["demo", "frame", "timestamp", "joint", "x", "y", "z", "reproj_err_px",
                                            "num_views", "status"])
    kp2d = pd.DataFrame(rows_2d, columns=["demo", "camera", "frame", "timestamp", "joint", "u", "v", "confidence"])
    tcp = panda_fk(np.tile([0.0, -0.6, 0.0, -2.2, 0.0, 1.7, 0.8], (T, 1)) + np.linspace(0, 0.3, T)[:, None])
    closed = (np.arange(T) > 5).astype(float)
    traj = unified_table("d", "human", "push_plate", np.arange(T), np.arange(T) / 10, tcp[:, :3, 3], tcp[:, :3, :3],
                         closed, np.where(closed > 0, 0.02, 0.07))
    frames = {cam: (lambda: (np.full((240, 320, 3), 40 + 10 * t, np.uint8) for t in range(T))) for cam in rig.cameras}
    return DemoView("push_plate-human-0001", "human", "push_plate", 10.0, T, trajectory=traj, rig=rig, frames=frames,
                    keypoints_2d=kp2d, points_3d=points, segmenter=_SquareSegmenter(), kstar={0: 14, 4: 100, 8: 2})


def test_demo_recording_has_every_layer(tmp_path):
    out = tmp_path / "demo.rrd"
    counts = write_demo_recording(_view(), out)
    assert counts["images"] == 2 * T and counts["keypoints_2d"] == 2 * T and counts["hand_3d"] == T
    assert counts["tcp"] == T and counts["kstar"] == 3 and counts["masks"] == 2 * T
    paths = entity_paths(out)
    for cam in ("cam0", "cam1"):
        assert f"/world/cameras/{cam}" in paths  # pose + pinhole (static)
        for sub in ("image", "image/keypoints", "image/masks"):
            assert "frame" in paths[f"/world/cameras/{cam}/{sub}"], sub
    for entity in ("/world/hand", "/world/tcp", "/plots/gripper/closed", "/plots/gripper/width", "/plots/kstar"):
        assert {"frame", "time"} <= paths[entity], entity
    assert "/world/tcp_path" in paths


def test_rollout_recording(tmp_path):
    rig = Rig("calib_000", two_camera_rig())
    steps = [RolloutStep(t, np.array([0.5, 0.0, 0.3 - 0.01 * t]), np.array([0.0, 1.0, 0.0, 0.0]), 0.08,
                         target_pos=np.array([0.5, 0.0, 0.29 - 0.01 * t]), gripper_closed=t > 3,
                         plan=np.tile([0.5, 0.0, 0.2], (4, 1)) if t % 3 == 0 else None,
                         plan_closed=np.array([False, False, True, True]) if t % 3 == 0 else None,
                         images={"cam0": np.zeros((240, 320, 3), np.uint8)},
                         objects={"plate": np.array([0.5, 0.1, 0.02])},
                         objects_true={"plate": np.array([0.51, 0.1, 0.01])}) for t in range(6)]
    out = tmp_path / "rollout.rrd"
    counts = log_counts = write_rollout_recording(steps, out, fps=10, rig=rig, objects=("plate",), outcome="success")
    assert log_counts == {"steps": 6, "images": 6, "plans": 2, "objects": 6}, counts
    paths = entity_paths(out)
    for entity in ("world/plan", "world/plan/points", "world/tcp", "world/target", "world/objects",
                   "world/objects_true", "world/cameras/cam0/image", "plots/gripper/width", "plots/object_error_m"):
        assert "frame" in paths[f"/rollout/{entity}"], entity
    assert "/rollout/world/tcp_path" in paths and "/rollout/outcome" in paths


# --- `xdiff view --rollout`: a stored policy rolled out in the simulator ----------------------------------

ROLLOUT_TASK = "push_plate"


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    """A 2-step robot-only policy saved as an artifact (what `DiffusionPolicy.load(dir)` reads)."""
    from builders.synthetic_policy import few_step_policy

    folder = tmp_path_factory.mktemp("rollout_view") / "policy"
    few_step_policy(ROLLOUT_TASK, close_gripper_after=10).save(folder)
    return folder


def test_recorded_rollout_is_the_rollout(tiny_policy):
    """The viewer's frame-by-frame driver gives run_rollout's outcome, plans and final pose."""
    from pipeline.eval.starts import initial_state
    from pipeline.runtime.config import RolloutConfig
    from pipeline.runtime.episode import run_rollout
    from pipeline.runtime.executor import action_to_pose
    from pipeline.interop.rerun_view import record_rollout
    from pipeline.learning.policy import DiffusionPolicy
    from pipeline.sim.generate import rig_truth
    from pipeline.geometry.rig import rig_from_json
    from pipeline.sim.render import CameraRenderer
    from pipeline.sim.robot_model import HOME_Q
    from pipeline.sim.scene import SimWorld
    from pipeline.sim.tasks import get_task

    class Recording:
        def __init__(self, policy):
            self.policy, self.actions = policy, []

        def __getattr__(self, name):
            return getattr(self.policy, name)

        def predict_action(self, obs, **kwargs):
            self.actions.append(self.policy.predict_action(obs, **kwargs))
            return self.actions[-1]

    world = SimWorld(get_task(ROLLOUT_TASK))
    world.reset(HOME_Q, 0.08)
    rig = rig_from_json(rig_truth(world, "calib_000"))
    renderer = CameraRenderer(world)
    try:
        state, cfg = initial_state(ROLLOUT_TASK, 1, 7), RolloutConfig(timeout_factor=0.2)
        local = Recording(DiffusionPolicy.load(tiny_policy))
        expected = run_rollout(local, world, renderer, rig, state, rollout=1, seed=3, cfg=cfg)
        tcp_expected = world.tcp_pose().copy()
        got = record_rollout(DiffusionPolicy.load(tiny_policy), world, renderer, rig, state, rollout=1, seed=3,
                             cfg=cfg, every_frame=True)
    finally:
        renderer.close()
    assert got.result.to_dict() == expected.to_dict()
    assert np.array_equal(world.tcp_pose(), tcp_expected)
    assert [s.frame for s in got.steps] == list(range(expected.frames + 1))
    planned = [s for s in got.steps if s.plan is not None]
    assert len(planned) == len(local.actions) >= 2
    for step, actions in zip(planned, local.actions):
        want = np.array([action_to_pose(np.asarray(a, float), local.action_columns)[0][:3, 3] for a in actions])
        assert np.array_equal(step.plan, want) and step.observed and set(step.images) == {"cam0", "cam1"}
    assert all(s.images for s in got.steps[1:])  # every frame rendered for the viewer
    assert set(got.steps[-1].objects_true) == set(world.task.objects)
    assert np.array_equal(got.steps[-1].tcp_pos, tcp_expected[:3, 3])  # the executed path is the measured TCP


def test_view_rollout_command_writes_the_rollouts(tiny_policy, tmp_path):
    from click.testing import CliRunner
    import cv2

    from pipeline.cli.interop_commands import view_command

    out, png = tmp_path / "rollouts.rrd", tmp_path / "rollouts.png"
    result = CliRunner().invoke(view_command, ["--rollout", str(tiny_policy), "--starts", "2", "--first-start", "3",
                                               "--timeout-factor", "0.2", "--out", str(out), "--png", str(png)])
    assert result.exit_code == 0, result.output
    assert "start 3:" in result.output and "start 4:" in result.output and "successes" in result.output
    paths = entity_paths(out)
    assert "/summary" in paths
    for start in ("start_003", "start_004"):
        p = f"/rollouts/{start}"
        assert f"{p}/outcome" in paths and f"{p}/world/tcp_path" in paths
        assert f"{p}/world/cameras/cam0" in paths and f"{p}/world/cameras/cam1" in paths  # pinholes (static)
        for entity in ("world/cameras/cam0/image", "world/cameras/cam1/image", "world/plan", "world/plan/points",
                       "world/tcp", "world/target", "world/objects_true", "plots/gripper/width"):
            assert {"frame", "time"} <= paths[f"{p}/{entity}"], entity
    picture = cv2.imread(str(png))
    assert picture is not None and picture.shape[0] > 200 and picture.shape[1] > 800


def test_view_rollout_command_bad_input(tiny_policy, tmp_path):
    from click.testing import CliRunner

    from pipeline.cli.interop_commands import view_command

    missing = CliRunner().invoke(view_command, ["--rollout", str(tmp_path / "nope"), "--out", str(tmp_path / "x.rrd")])
    assert missing.exit_code != 0 and "nope" in missing.output and "Traceback" not in missing.output
    both = CliRunner().invoke(view_command, ["some-demo", "--rollout", str(tiny_policy)])
    assert both.exit_code == 2 and "either DEMO or --rollout" in both.output
    task = CliRunner().invoke(view_command, ["--rollout", str(tiny_policy), "--task", "fly_away",
                                             "--out", str(tmp_path / "y.rrd")])
    assert task.exit_code != 0 and "fly_away" in task.output and not (tmp_path / "y.rrd").exists()
