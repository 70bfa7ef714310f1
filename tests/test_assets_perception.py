"""Per-demo object state: a rendered robot demo with video gets object columns; the fan-in joins them
only when every demo of the task has them."""

import os
import shutil

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import dagster as dg  # noqa: E402
import pandas as pd  # noqa: E402

from assets_defs.stages.perception import robot_object_state  # noqa: E402
from assets_defs.stages.robot import robot_trajectory  # noqa: E402
from assets_defs.resources import ModelIOManager, ParquetJsonIOManager, RawData, Settings, Store  # noqa: E402

TASK = "push_plate"


def test_robot_object_state_from_video_and_join(tmp_path):
    from builders.synthetic_scenes import write_mini_dataset

    write_mini_dataset(tmp_path, TASK, num_frames=3)
    demo = f"{TASK}-robot-0000"
    out = tmp_path / "out"
    (out / "camera_rig").mkdir(parents=True)
    shutil.copy(tmp_path / "truth" / "calibration" / "calib_000" / "rig.json", out / "camera_rig" / "calib_000.json")
    instance = dg.DagsterInstance.ephemeral()
    instance.add_dynamic_partitions("robot_demos", [demo])
    result = dg.materialize(
        [robot_trajectory, robot_object_state], partition_key=demo, instance=instance,
        resources={"raw": RawData(root=str(tmp_path / "raw")), "store": Store(base_path=str(out)),
                   "io_manager": ParquetJsonIOManager(base_path=str(out)), "settings": Settings(preset="ci")})
    assert result.success
    state = pd.read_parquet(out / "robot_object_state" / f"{demo}.parquet")
    assert len(state) == 3 and list(state["frame"]) == [0, 1, 2]
    xyz = [c for c in state.columns if c.startswith("obj_") and c[-2:] in ("_x", "_y", "_z")]
    assert xyz
    meta = result.asset_materializations_for_node("robot_object_state")[0].metadata
    assert meta["has_video"].value is True and meta["dagster/row_count"].value == 3
    assert any(k.startswith("plot/robot_object_state/") for k in meta)
    assert (out / "observations" / "robot_object_state" / f"{demo}.parquet").exists()
    checks = {c.check_name: c for c in result.get_asset_check_evaluations()}
    assert "worst_object_visibility" in checks["object_visibility"].metadata

    # The fan-in: a demo without object state (no video) is left out of a task that has object state, never the
    # task's objects.
    from pipeline.learning.learning_config import ChunkConfig
    from pipeline.learning.dataset import DemoOutputs, assemble_task_chunks

    traj = pd.read_parquet(out / "robot_trajectory" / f"{demo}.parquet")
    measured = {c[: -len("_valid")] for c in state.columns if c.endswith("_valid") and state[c].any()}
    usable = {"usable": True, "reason": "", "raw_hash": "h", "feasible": True}
    task = assemble_task_chunks(TASK, [DemoOutputs(demo, "robot", usable, traj, state),
                                       DemoOutputs("novideo", "robot", usable, traj.assign(demo="novideo"), None)],
                                ChunkConfig(horizon=2, n_obs_steps=1, n_action_steps=1))
    assert task.object_columns == sorted(f"{b}_{a}" for b in measured for a in "xyz")
    assert list(task.excluded) == ["novideo"] and task.demos == [demo]
    assert task.excluded["novideo"].startswith("no object state (no video) while other demos of task push_plate")


def test_report_from_stored_evaluations(tmp_path):
    import json

    from assets_defs.stages.evaluation import report

    out = tmp_path / "out"
    (out / "evaluation").mkdir(parents=True)
    outcome = dict(rollout=0, success=True, failure_mode=None, frames=10, seconds_simulated=1.0, collision=False,
                   joint_limit_steps=0, max_lift_m=0.0)
    methods = {m: {"0": {"successes": s, "rollouts": 2, "videos": [],
                         "outcomes": [outcome, {**outcome, "rollout": 1, "success": bool(s - 1),
                                                "failure_mode": None if s - 1 else "timeout"}]}}
               for m, s in (("robot_only", 1), ("xdiffusion", 2))}
    (out / "evaluation" / f"{TASK}.json").write_text(json.dumps({"task": TASK, "methods": methods,
                                                                  "config": {"rollouts": 2}}))
    instance = dg.DagsterInstance.ephemeral()
    instance.add_dynamic_partitions("tasks", [TASK])
    result = dg.materialize([report], instance=instance,
                            resources={"store": Store(base_path=str(out)), "settings": Settings(preset="ci"),
                                       "io_manager": ParquetJsonIOManager(base_path=str(out))})
    assert result.success
    meta = result.asset_materializations_for_node("report")[0].metadata
    assert "| task |" in meta["report"].value and any(k.startswith("plot/") for k in meta)
    md = meta["report"].value
    assert "git revision: `None`" not in md and "nan" not in md and "None robot demos" not in md
    assert "config preset `ci`" in md
    stored = json.loads((out / "report.json").read_text())
    assert stored["summary"][TASK]["xdiffusion"]["successes"] == 2


def test_evaluation_rolls_out_a_stored_policy(tmp_path):
    """One short rollout of a 2-step policy stored the way policy_<method> stores it."""
    import json

    import numpy as np

    from builders import sample
    from assets_defs.stages.evaluation import evaluation
    from pipeline.runtime.observer import robot_q
    from pipeline.learning import TrainConfig, UNetConfig, build_chunks, train_policy
    from pipeline.learning.learning_config import OptimConfig, to_dict
    from pipeline.schema import Q_COLUMNS
    from pipeline.sim.generate import rig_truth
    from pipeline.sim.robot_model import HOME_Q
    from pipeline.sim.scene import SimWorld
    from pipeline.sim.tasks import get_task

    world = SimWorld(get_task(TASK))
    world.reset(HOME_Q, 0.08)
    q0 = robot_q(world.tcp_pose(), False)
    rows = [{"demo": f"d{d}", "embodiment": "robot", "task": TASK, "frame": f,
             **dict(zip(Q_COLUMNS, q0 + np.array([0.005 * f, 0.002 * d, -0.002 * f, 0, 0, 0, 0])))}
            for d in range(2) for f in range(20)]
    chunks = build_chunks(pd.DataFrame(rows))
    cfg = TrainConfig(method="robot_only", num_steps=2, batch_size=8, progress=False,
                      unet=UNetConfig(down_dims=[16, 32]), optim=OptimConfig(warmup_steps=1))
    policy = train_policy(chunks, cfg).policy
    out = tmp_path / "out"
    models = ModelIOManager(base_path=str(out))
    policy.save(models.folder("policy_robot_only", TASK))
    from pipeline.quality import verdict_row

    (out / "robot_verdict").mkdir(parents=True)
    verdict_row(f"{TASK}-robot-0000", "robot", TASK, "h", []).to_parquet(
        out / "robot_verdict" / f"{TASK}-robot-0000.parquet")
    (out / "camera_rig").mkdir(parents=True)
    (out / "camera_rig" / "calib_000.json").write_text(json.dumps(rig_truth(world, "calib_000")))
    sample.write_robot(tmp_path / "raw", f"{TASK}-robot-0000", seed=0)
    instance = dg.DagsterInstance.ephemeral()
    instance.add_dynamic_partitions("tasks", [TASK])
    instance.add_dynamic_partitions("robot_demos", [f"{TASK}-robot-0000"])
    result = dg.materialize([evaluation], partition_key=TASK, instance=instance, resources={
        "raw": RawData(root=str(tmp_path / "raw")), "store": Store(base_path=str(out)),
        "io_manager": ParquetJsonIOManager(base_path=str(out)), "model_io_manager": models,
        "settings": Settings(preset="ci", overrides={"evaluation.rollouts": 1, "evaluation.videos": 0,
                                                     "evaluation.timeout_factor": 0.05, "torch_threads": 1,
                                                     "evaluation.methods": ["robot_only",
                                                                            "demodiffusion_sdedit"]})})
    assert result.success
    stored = json.loads((out / "evaluation" / f"{TASK}.json").read_text())
    entry = stored["methods"]["robot_only"]["0"]
    assert entry["rollouts"] == 1 and len(entry["outcomes"]) == 1
    sdedit = stored["methods"]["demodiffusion_sdedit"]["0"]  # robot_only's policy denoising the start's human demo
    assert sdedit["policy_of"] == "robot_only" and len(sdedit["outcomes"]) == 1
    assert "reference_strategy" in sdedit["outcomes"][0]


def test_policy_tracks_trains_on_stored_masked_images(tmp_path):
    """policy_tracks: training_chunks' rows with the stored masked images (every camera stacked) as the
    state, the registered image encoder; a demo without stored images is left out and reported."""
    import json

    import numpy as np

    from assets_defs.stages.training import POLICY_ASSETS
    from pipeline.learning.policy import DiffusionPolicy
    from pipeline.learning import build_chunks
    from pipeline.learning.data import q_columns
    from pipeline.perception.observation_store import observation_rows
    from pipeline.schema import Q_COLUMNS

    out = tmp_path / "out"
    rng = np.random.default_rng(0)
    frames = 20
    demos = {"r-0": "robot", "h-0": "human", "h-1": "human"}
    rows = [{"demo": d, "embodiment": e, "task": TASK, "frame": f,
             **dict(zip(Q_COLUMNS, [0.4 + 0.01 * f, 0.0, 0.2, np.pi, 0.0, 0.0, float(f > 10)]))}
            for d, e in demos.items() for f in range(frames)]
    chunks = build_chunks(pd.DataFrame(rows))
    (out / "training_chunks").mkdir(parents=True)
    import pyarrow.parquet as pq

    pq.write_table(chunks.to_arrow({}), out / "training_chunks" / f"{TASK}.parquet")
    from pipeline.geometry.rig import Rig
    from builders.synthetic_rig import two_camera_rig

    (out / "camera_rig").mkdir(parents=True)  # Motion Tracks' actions are pixels of the store's one calibrated rig
    (out / "camera_rig" / "calib_000.json").write_text(json.dumps(Rig("calib_000", two_camera_rig()).to_json()))
    for demo, asset in (("r-0", "robot_object_state"), ("h-0", "object_state")):  # h-1: no video, no images
        table = pd.concat([observation_rows(demo, cam, rng.integers(0, 255, (frames, 24, 24, 3), dtype=np.uint8),
                                            np.zeros((frames, 0), bool), ()) for cam in ("cam1", "cam0")])
        (out / "observations" / asset).mkdir(parents=True, exist_ok=True)
        table.to_parquet(out / "observations" / asset / f"{demo}.parquet")
    instance = dg.DagsterInstance.ephemeral()
    instance.add_dynamic_partitions("tasks", [TASK])
    models = ModelIOManager(base_path=str(out))
    settings = Settings(preset="ci", overrides={"image_policy.num_steps": 2, "image_policy.batch_size": 4,
                                                "perception.policy_image_size": 16, "image_policy.encoder_widths": [8, 16],
                                                "torch_threads": 1})
    (policy_tracks,) = [a for a in POLICY_ASSETS if a.key == dg.AssetKey("policy_tracks")]
    result = dg.materialize([policy_tracks], partition_key=TASK, instance=instance, resources={
        "store": Store(base_path=str(out)), "model_io_manager": models, "settings": settings})
    assert result.success
    meta = result.asset_materializations_for_node("policy_tracks")[0].metadata
    assert meta["trained"].value is True
    assert list(meta["demos_without_images"].value) == ["h-1"]
    assert meta["chunks"].value == sum(chunks.demo != "h-1")
    config = json.loads((out / "policy_tracks" / TASK / "config.json").read_text())
    # Masked images of both cameras + one plane of the gripper points in 2D; actions: pixel tracks per camera.
    assert config["train"]["encoder"]["name"] == "masked_image_proprio_cnn" and config["obs_shape"] == [7, 16, 16]
    assert config["state_columns"][:2] == ["masked_image", "proprio_tracks"]
    assert all(c.startswith("trk_") or c == "gripper" for c in config["action_columns"]), config["action_columns"]
    assert len(config["action_columns"]) == 13 and q_columns("rot6d")[0] not in config["action_columns"]
    policy = DiffusionPolicy.load(models.folder("policy_tracks", TASK))
    chunk = policy.predict_chunk(np.zeros((2, 7, 16, 16), np.float32))
    assert chunk.shape == (16, 13) and np.isfinite(chunk).all()


def test_image_chunks_like_keeps_rows_and_windows():
    import numpy as np

    from pipeline.learning import build_chunks
    from pipeline.learning.image_chunks import image_chunks_like
    from pipeline.schema import Q_COLUMNS

    rows = [{"demo": "d", "embodiment": "robot", "frame": f, **dict(zip(Q_COLUMNS, [0.01 * f, 0, 0, 0, 0, 0, 0]))}
            for f in range(5, 25)]  # a gap-free run starting at frame 5
    chunks = build_chunks(pd.DataFrame(rows))
    images = {"d": np.arange(30, dtype=np.uint8)[:, None, None, None] * np.ones((1, 3, 2, 2), np.uint8)}
    out = image_chunks_like(chunks, images)
    assert torch_equal(out.actions, chunks.actions) and list(out.frame) == list(chunks.frame)
    firsts = out.obs[:, :, 0, 0, 0].numpy() * 255
    expected = np.stack([np.clip([f - 1, f], 5, None) for f in chunks.frame])
    assert np.allclose(firsts, expected)


def torch_equal(a, b) -> bool:
    import torch

    return bool(torch.equal(a, b))
