"""Per demo (human and robot): object_state / robot_object_state, from the raw demo videos.

Each asset (downstream of the demo's unified trajectory, whose gripper pose the masked images
overlay) segments the task objects in every camera frame (`pipeline.perception`, colour
segmenter by default), triangulates them with the calibrated rig, and stores the object-state
table (demo, frame, obj_<name>_{x,y,z,valid}) as Parquet; the masked-image observations go next to
it under `<outputs>/observations/<asset>/<demo>.parquet`. A demo without video (e.g. the synthetic
keypoint-only demos) gets an empty table (no rows, `has_video = False`): it then has no object state
and `training_chunks` leaves the object columns out of its task.
"""

import hashlib

import dagster as dg
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from assets_defs.plots import plot_metadata
from assets_defs.raw import human_demos, robot_demos
from assets_defs.stages.common import ALL_SESSIONS, check_result, data_errors_as_failures, raw_data_version
from assets_defs.storage import OutputStore, RawData, atomic_write
from pipeline.geometry.rig import rig_from_json
from pipeline.io.layout import camera_dir, demo_dir, read_meta
from pipeline.perception.demo import build_demo_observations
from pipeline.perception.store import decode_png
from pipeline.perception.video import camera_source

MISSING: dict[str, str] = {}
ASSETS: list = []

MIN_OBJECT_VISIBILITY = 0.5  # every task object triangulated (seen by >= 2 cameras) in this fraction of frames
RIG_DEP = dg.AssetDep("camera_rig", partition_mapping=ALL_SESSIONS)
OBJECT_STATE_ASSETS = {"human": "object_state", "robot": "robot_object_state"}


def has_video(raw: RawData, embodiment: str, demo: str, cameras) -> bool:
    ddir = demo_dir(raw.path(), embodiment, demo)
    for cam in cameras:
        try:
            camera_source(camera_dir(ddir, cam, demo), demo=demo)
        except Exception:  # DataError: no video.mp4 / frames/ for this camera
            return False
    return bool(cameras)


def _thumbnail(observations: pd.DataFrame, demo: str):
    cams = sorted(observations["camera"].unique())
    frames = observations["frame"]
    mid = int(frames.max()) // 2
    fig, axes = plt.subplots(1, len(cams), figsize=(2.2 * len(cams), 2.4), squeeze=False)
    for ax, cam in zip(axes[0], cams):
        row = observations[(observations["camera"] == cam) & (frames == mid)].iloc[0]
        ax.imshow(decode_png(row["png"], demo=demo, frame=mid))
        ax.set_title(f"{cam} frame {mid}", fontsize=7)
        ax.axis("off")
    return fig


def _object_state(context: dg.AssetExecutionContext, raw: RawData, store: OutputStore, embodiment: str,
                  trajectory: pd.DataFrame):
    demo = context.partition_key
    asset = OBJECT_STATE_ASSETS[embodiment]
    with data_errors_as_failures():
        meta = read_meta(raw.path(), embodiment, demo)
    try:
        rig_obj = store.read_json("camera_rig", meta.calibration)
    except FileNotFoundError as exc:
        raise dg.Failure(description=f"camera_rig for calibration session {meta.calibration!r} is not "
                                     f"materialized [field=calibration]") from exc
    rig_bytes = store.asset_path("camera_rig", meta.calibration, ".json").read_bytes()
    version = raw_data_version(context, demo_dir(raw.path(), embodiment, demo), hashlib.sha256(rig_bytes).hexdigest())
    if not has_video(raw, embodiment, demo, meta.cameras):
        empty = pd.DataFrame({"demo": pd.Series([], dtype=str), "frame": pd.Series([], dtype=np.int32)})
        yield dg.Output(empty, data_version=version, metadata={"has_video": False})
        yield check_result("object_visibility", False, blocking_severity=False, has_video=False,
                           reason="demo has no video: no object state")
        return
    with data_errors_as_failures():
        rig = rig_from_json(rig_obj, store.asset_path("camera_rig", meta.calibration, ".json"))
        result = build_demo_observations(raw.path(), embodiment, demo, rig, trajectory=trajectory)
    state = result.object_state
    valid_cols = [c for c in state.columns if c.startswith("obj_") and c.endswith("_valid")]
    visibility = {c[len("obj_"):-len("_valid")]: round(float(state[c].mean()), 4) for c in valid_cols}
    obs_path = store.asset_path(f"observations/{asset}", demo, ".parquet")
    obs_table = pa.Table.from_pandas(result.observations, preserve_index=False)
    atomic_write(obs_path, lambda fh: pq.write_table(obs_table, fh))
    yield dg.Output(state, data_version=version, metadata={
        "has_video": True, "objects": dg.MetadataValue.json(sorted(visibility)),
        "visibility": dg.MetadataValue.json(visibility),
        "observations_uri": dg.MetadataValue.path(str(obs_path)),
        "observation_rows": len(result.observations),
        **plot_metadata(_thumbnail(result.observations, demo), f"{asset}/{demo}_masked", store)})
    worst = min(visibility.values()) if visibility else 0.0
    yield check_result("object_visibility", worst >= MIN_OBJECT_VISIBILITY, blocking_severity=False,
                       has_video=True, worst_object_visibility=worst, threshold=MIN_OBJECT_VISIBILITY)


_CHECK_DESC = f"every task object is triangulated in >= {MIN_OBJECT_VISIBILITY:.0%} of frames (warn; no video: warn)"


def _object_state_asset(embodiment: str, partitions_def, trajectory_asset: str, group: str, doc: str):
    """The object-state asset of one embodiment: same body, its own partitions, trajectory input and check."""
    name = OBJECT_STATE_ASSETS[embodiment]

    @dg.asset(
        name=name, partitions_def=partitions_def, deps=[dg.AssetKey(f"raw_{embodiment}_demo"), RIG_DEP],
        ins={"trajectory": dg.AssetIn(trajectory_asset)}, group_name=group,
        code_version="object-state-v1", kinds={"opencv", "parquet"},
        check_specs=[dg.AssetCheckSpec("object_visibility", asset=name, blocking=False, description=_CHECK_DESC)],
        description=doc,
    )
    def _asset(context: dg.AssetExecutionContext, trajectory: pd.DataFrame, raw: RawData, store: OutputStore):
        yield from _object_state(context, raw, store, embodiment, trajectory)

    return _asset


object_state = _object_state_asset(
    "human", human_demos, "retargeted_trajectory", "human",
    "Task-object keypoints per frame (segmented in every camera, triangulated), and masked images with the "
    "retargeted gripper drawn in.")
robot_object_state = _object_state_asset(
    "robot", robot_demos, "robot_trajectory", "robot",
    "Task-object keypoints per frame of a robot demo (same segmenter and rig as the human demos).")


from assets_defs.stages import human as _human  # noqa: E402

if "retargeted_trajectory" in _human.MISSING:
    MISSING["object_state"] = "needs retargeted_trajectory"
else:
    ASSETS.append(object_state)
ASSETS.append(robot_object_state)
