"""The fan-in: every per-demo output of a task -> the task's training chunks, plus who was left out and why.

    demos = load_task_demos(store, "push_plate", human_ids, robot_ids)   # per-demo outputs in an OutputStore
    task = assemble_task_chunks("push_plate", demos, ChunkConfig(), current_hashes=hashes)
    task.chunks, task.excluded, task.object_columns, task.feasible

The asset graph's `training_chunks` and the bench's task table are this function applied to the same
per-demo outputs (the same output-store layout), so a bench result is a result of the product's data path.

Rules, in order, for each demo:
1. its verdict row (pipeline.quality) says usable, and it was made from the demo's *current* raw content
   (`current_hashes`; a demo whose raw bytes changed since its last successful processing is stale);
2. where the task has object state (some usable demo has video), the demo has object state too -- a demo
   without it is left out, never the task's objects; object points hold their last estimate through
   frames where an object was not triangulated (as the rollout observer does);
3. chunks come from the demo's longest run of frames whose state and action columns are finite, at least one
   horizon long (chunks never span a pose gap).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Iterator, Optional

import numpy as np
import pandas as pd

from pipeline.learning.learning_config import ChunkConfig
from pipeline.learning.data import (ChunkSet, build_chunks, concat_chunks, resolve_action_columns,
                                    resolve_state_columns, with_rot6d)
from pipeline.quality import longest_finite_run
from pipeline.schema import Q_COLUMNS

# The output-store layout the per-demo stages write (asset names of the Dagster graph).
TRAJECTORY_ASSET = {"human": "human_trajectory", "robot": "robot_trajectory"}
OBJECT_STATE_ASSET = {"human": "object_state", "robot": "robot_object_state"}
VERDICT_ASSET = {"human": "human_verdict", "robot": "robot_verdict"}
FEASIBILITY_ASSET = "feasibility_replay"


def observations_asset(embodiment: str) -> str:
    """Where the masked images of a demo are stored: observations/<object-state asset>/<demo>.parquet."""
    return f"observations/{OBJECT_STATE_ASSET[embodiment]}"


@dataclass
class DemoOutputs:
    """What the per-demo stages stored for one demo."""
    demo: str
    embodiment: str
    verdict: dict  # one verdict row (pipeline.quality.VERDICT_COLUMNS)
    trajectory: Optional[pd.DataFrame]
    object_state: Optional[pd.DataFrame] = None


@dataclass
class TaskChunks:
    task: str
    chunks: Optional[ChunkSet]  # None when no demo could be used
    excluded: dict[str, str] = field(default_factory=dict)  # demo -> why it is not in `chunks`
    object_columns: list[str] = field(default_factory=list)
    feasible: dict[str, bool] = field(default_factory=dict)  # human demo -> feasibility replay verdict

    @property
    def demos(self) -> list[str]:
        return [] if self.chunks is None else self.chunks.demos()

    def to_arrow(self):
        return self.chunks.to_arrow(self.feasible)


def _object_xyz(state: pd.DataFrame, columns: list[str]) -> pd.DataFrame:
    """frame + object x/y/z columns, each held at its last estimate (first estimate before it)."""
    from pipeline.eval.observe import backfill

    ordered = state.sort_values("frame")
    values = np.array(ordered[columns].to_numpy(float))  # a writable copy (pandas may hand out a read-only view)
    for j, col in enumerate(columns):
        valid_col = col.rsplit("_", 1)[0] + "_valid"
        if valid_col in ordered.columns:
            values[~ordered[valid_col].to_numpy(bool), j] = np.nan
    out = pd.DataFrame(backfill(values), columns=columns)
    out.insert(0, "frame", ordered["frame"].to_numpy())
    return out


def _object_columns_of(state: Optional[pd.DataFrame]) -> list[str]:
    """obj_<name>_{x,y,z} of every object triangulated in at least one frame of the demo."""
    if state is None or state.empty:
        return []
    cols = []
    for name in state.columns:
        if name.startswith("obj_") and name.endswith("_valid") and state[name].astype(bool).any():
            base = name[: -len("_valid")]
            cols += [f"{base}_{a}" for a in "xyz" if f"{base}_{a}" in state.columns]
    return cols


def assemble_task_chunks(task: str, demos: Iterable[DemoOutputs], cfg: ChunkConfig, *,
                         current_hashes: Optional[dict[str, str]] = None) -> TaskChunks:
    """The task's chunks from its demos' stored outputs (rules in the module docstring)."""
    out = TaskChunks(task, None)
    usable: list[DemoOutputs] = []
    for d in sorted(demos, key=lambda d: (d.embodiment != "robot", d.demo)):
        v = d.verdict
        if d.embodiment == "human" and v.get("feasible") is not None and not pd.isna(v.get("feasible")):
            out.feasible[d.demo] = bool(v["feasible"])
        if not bool(v.get("usable")):
            out.excluded[d.demo] = str(v.get("reason") or "verdict: not usable")
        elif current_hashes is not None and current_hashes.get(d.demo) != v.get("raw_hash"):
            out.excluded[d.demo] = ("stale: the raw folder changed since the demo was last processed successfully"
                                    if d.demo in current_hashes else "the raw folder is gone")
        elif d.trajectory is None or d.trajectory.empty:
            out.excluded[d.demo] = "no stored trajectory"
        else:
            usable.append(d)
    with_objects = [d for d in usable if _object_columns_of(d.object_state)]
    if with_objects:
        columns = sorted(set().union(*(_object_columns_of(d.object_state) for d in with_objects)))
        kept = []
        for d in usable:
            missing = sorted(set(columns) - set(_object_columns_of(d.object_state)))
            if missing:
                why = "no object state (no video)" if d.object_state is None or d.object_state.empty else \
                    f"objects never triangulated: {sorted({c.rsplit('_', 1)[0] for c in missing})}"
                out.excluded[d.demo] = why
            else:
                kept.append(d)
        usable, out.object_columns = kept, columns
    parts = []
    for d in usable:
        frame = d.trajectory
        if out.object_columns:
            frame = frame.drop(columns=[c for c in out.object_columns if c in frame.columns]).merge(
                _object_xyz(d.object_state, out.object_columns).astype({"frame": frame["frame"].dtype}),
                on="frame", how="left")
        frame = with_rot6d(frame)
        needed = [*resolve_state_columns(frame.columns, cfg), *resolve_action_columns(cfg),
                  *(Q_COLUMNS if cfg.state_kind == "keypoints" else [])]  # keypoint state: from the axis-angle pose
        run = longest_finite_run(frame, list(dict.fromkeys(needed)))
        if len(run) < cfg.horizon:
            out.excluded[d.demo] = f"longest gap-free run is {len(run)} frames (< horizon {cfg.horizon})"
            continue
        parts.append(build_chunks(run, cfg, source=d.demo))
    out.chunks = concat_chunks(parts) if parts else None
    return out


def task_verdict_rows(store, task: str, embodiment: str, ids: Iterable[str],
                      columns: Optional[list[str]] = None) -> list[dict]:
    """The stored verdict rows of `task`'s demos among `ids` (one embodiment), read as one filtered dataset."""
    import pyarrow.dataset as pads

    verdicts = store.dataset(VERDICT_ASSET[embodiment], ids)
    if verdicts is None:
        return []
    return verdicts.to_table(filter=pads.field("task") == task, columns=columns).to_pylist()


def load_task_demos(store, task: str, human_ids: Iterable[str], robot_ids: Iterable[str]) -> Iterator[DemoOutputs]:
    """The stored per-demo outputs of `task`'s demos among the given ids (an OutputStore, pipeline.io.store).

    Only the small verdict rows are read for every demo; trajectories and object state only for the task's."""
    for embodiment, ids in (("robot", robot_ids), ("human", human_ids)):
        for row in task_verdict_rows(store, task, embodiment, ids):
            demo = row["demo"]
            traj_asset, obj_asset = TRAJECTORY_ASSET[embodiment], OBJECT_STATE_ASSET[embodiment]
            trajectory = store.read_frame(traj_asset, demo) if store.exists(traj_asset, demo) else None
            state = store.read_frame(obj_asset, demo) if store.exists(obj_asset, demo) else None
            yield DemoOutputs(demo, embodiment, row, trajectory, state)


def raw_hashes(raw_root, demos: Iterable[DemoOutputs]) -> dict[str, str]:
    """Current content hash of each demo's raw folder (absent when the folder is gone)."""
    from pipeline.io.folder_hash import content_hash
    from pipeline.io.layout import demo_dir

    out = {}
    for d in demos:
        folder = demo_dir(raw_root, d.embodiment, d.demo)
        if folder.is_dir():
            out[d.demo] = content_hash(folder)
    return out


MANIFEST_COLUMNS = ["demo", "embodiment", "usable", "reason", "outputs_sha256"]


def task_manifest(store, task: str, human_ids: Iterable[str], robot_ids: Iterable[str]) -> pd.DataFrame:
    """One row per demo of `task` among the given ids: its verdict and a sha256 over the stored bytes of every
    per-demo output the fan-in reads (verdict, trajectory, object state and masked images, feasibility replay).

    Its content changes when, and only when, one of *this task's* demos changes (or joins, or leaves), so the
    fan-in's lineage can hang off it instead of off every demo of every task."""
    import hashlib

    rows = []
    for embodiment, ids in (("robot", robot_ids), ("human", human_ids)):
        outputs = [VERDICT_ASSET[embodiment], TRAJECTORY_ASSET[embodiment], OBJECT_STATE_ASSET[embodiment],
                   observations_asset(embodiment)] + ([FEASIBILITY_ASSET] if embodiment == "human" else [])
        for row in task_verdict_rows(store, task, embodiment, ids, columns=["demo", "usable", "reason"]):
            digest = hashlib.sha256()
            for asset in outputs:
                if store.exists(asset, row["demo"]):
                    digest.update(f"{asset}\0".encode())
                    digest.update(store.asset_path(asset, row["demo"]).read_bytes())
            rows.append({"demo": row["demo"], "embodiment": embodiment, "usable": bool(row["usable"]),
                         "reason": str(row["reason"] or ""), "outputs_sha256": digest.hexdigest()})
    table = pd.DataFrame(rows, columns=MANIFEST_COLUMNS).sort_values(["embodiment", "demo"], kind="stable")
    return table.reset_index(drop=True)


def manifest_version(manifest: pd.DataFrame, code_version: str = "") -> str:
    """A short content hash of a task manifest (its data version in the asset graph)."""
    import hashlib

    text = manifest[MANIFEST_COLUMNS].to_csv(index=False)
    return hashlib.sha256(f"{code_version}\0{text}".encode()).hexdigest()[:32]


def task_chunks_from_store(store, raw_root, task: str, human_ids: Iterable[str], robot_ids: Iterable[str],
                           cfg: ChunkConfig) -> TaskChunks:
    """The fan-in as the asset graph and the bench run it: stored per-demo outputs -> the task's chunks."""
    demos = list(load_task_demos(store, task, human_ids, robot_ids))
    return assemble_task_chunks(task, demos, cfg, current_hashes=raw_hashes(raw_root, demos))


def stored_images(store, chunks: ChunkSet, size: int) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """{demo: (T, 3 * cameras, size, size) uint8} from the masked images the per-demo perception stage stored, for
    the demos of `chunks`; and demo -> why it has none."""
    from pipeline.perception.image_chunks import stack_cameras

    images, missing = {}, {}
    robot = set(chunks.demos("robot"))
    for demo in chunks.demos():
        asset = observations_asset("robot" if demo in robot else "human")
        if not store.exists(asset, demo):
            missing[demo] = "no stored masked images (no video)"
            continue
        table = store.read_frame(asset, demo, columns=["demo", "camera", "frame", "png"])
        if table.empty:
            missing[demo] = "stored observations are empty"
            continue
        images[demo] = stack_cameras(table, size)
    return images, missing


def image_state_chunks(store, chunks: ChunkSet, size: int, *, rig=None) -> tuple[Optional[ChunkSet], dict[str, str]]:
    """The image-state ChunkSet of the image method: `chunks`' rows with their state swapped for the stored masked
    images (every camera stacked, resized to `size`); None when no robot *and* human demo has images. Also
    demo -> why it has none.

    rig (Motion Tracks; e.g. `store_rig(store)`): the actions become the gripper points' pixel tracks in every
    camera of the calibrated rig and the state gets the 2D-point proprioception plane
    (pipeline.perception.image_chunks); None keeps the pose actions."""
    from pipeline.perception.image_chunks import image_chunks_like

    images, missing = stored_images(store, chunks, size)
    usable = chunks.select_demos(images)
    if len(usable.robot()) == 0 or len(usable.human()) == 0:
        return None, missing
    return image_chunks_like(usable, images, rig), missing


RIG_ASSET = "camera_rig"


def store_rig(store):
    """The calibrated rig of the store's one calibration session (camera_rig/<session>.json). Image-space tracks
    are pixels of one fixed rig, so a store with several sessions is refused."""
    from pipeline.errors import DataError
    from pipeline.geometry.rig import rig_from_json

    folder = store.folder(RIG_ASSET)
    sessions = sorted(p.name[: -len(".json")] for p in folder.iterdir() if p.name.endswith(".json")) \
        if folder.exists() else []
    if len(sessions) != 1:
        raise DataError(f"track actions need exactly one calibration session in the store, found {sessions}",
                        path=str(folder), field=RIG_ASSET)
    path = store.asset_path(RIG_ASSET, sessions[0], ".json")
    return rig_from_json(store.read_json(RIG_ASSET, sessions[0]), str(path))
