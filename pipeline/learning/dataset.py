"""The fan-in: every per-demo output of a task -> the task's training chunks, plus who was left out and why.

    demos = load_task_demos(store, "push_plate", human_ids, robot_ids, raw_root)   # outputs + current verdicts
    task = assemble_task_chunks("push_plate", demos, ChunkConfig())
    task.chunks, task.excluded, task.object_columns, task.feasible

The asset graph's `training_chunks` and the bench's task table are this function applied to the same
per-demo outputs (the same output-store layout), so a bench result is a result of the product's data path.

The fan-in decides nothing of its own: a demo is trained on when its verdict row, as it stands now, says usable
(pipeline.quality: the verdict's checks, `trainable` among them, then `current_verdict` -- the raw folder still
registered, with the bytes the verdict was made from -- and `current_object_state` -- the one object-state rule,
no demo without video in a task whose other registered demos have video, judged again on the raw tree as it
stands now: `task_video`). `excluded` is exactly the demos whose current verdict is not usable, with its
reason. The trainable rule (`chunkable_run`, `trainable`) is the one the verdict applies: chunks come from the
demo's longest run of frames whose state and action columns are finite, at least one horizon long (chunks never
span a pose gap); object points hold their last estimate through frames where an object was not triangulated (as
the rollout observer does).
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional

import numpy as np
import pandas as pd
import pyarrow.dataset as pads

from pipeline.learning.learning_config import ChunkConfig
from pipeline.learning.data import (ChunkSet, build_chunks, concat_chunks, resolve_action_columns,
                                    resolve_state_columns, with_rot6d)
from pipeline.errors import DataError, refusal
from pipeline.geometry.rig import rig_from_json
from pipeline.io import registry
from pipeline.io.layout import camera_dir, demo_dir, list_demos, read_meta
from pipeline.learning.image_chunks import image_chunks_like, stack_cameras
from pipeline.perception.video import camera_source
from pipeline.quality import Check, current_object_state, current_verdict, longest_finite_run, trainable_check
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


def backfill(values: np.ndarray) -> np.ndarray:
    """Fill NaN rows per column: leading ones with the first finite value, later ones hold the last."""
    out = np.array(values, dtype=float, copy=True)
    for j in range(out.shape[1]):
        col = out[:, j]
        ok = np.isfinite(col)
        if not ok.any():
            out[:, j] = 0.0
            continue
        first = int(np.argmax(ok))
        col[:first] = col[first]
        ok[:first] = True
        idx = np.where(ok, np.arange(len(col)), 0)
        np.maximum.accumulate(idx, out=idx)
        out[:, j] = col[idx]
    return out


def _object_xyz(state: pd.DataFrame, columns: list[str]) -> pd.DataFrame:
    """frame + object x/y/z columns, each held at its last estimate (first estimate before it)."""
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


def _untriangulated(state: Optional[pd.DataFrame]) -> list[str]:
    """The objects of a demo's object state that no frame triangulated."""
    if state is None or state.empty:
        return []
    return sorted(name[len("obj_"): -len("_valid")] for name in state.columns
                  if name.startswith("obj_") and name.endswith("_valid") and not state[name].astype(bool).any())


def training_frame(trajectory: pd.DataFrame, object_state: Optional[pd.DataFrame],
                   object_columns: list[str]) -> pd.DataFrame:
    """A demo's trajectory with the 6D rotation and, for `object_columns`, its held object points."""
    frame = trajectory
    if object_columns:
        frame = frame.drop(columns=[c for c in object_columns if c in frame.columns]).merge(
            _object_xyz(object_state, object_columns).astype({"frame": frame["frame"].dtype}), on="frame", how="left")
    return with_rot6d(frame)


def chunkable_run(frame: pd.DataFrame, cfg: ChunkConfig) -> pd.DataFrame:
    """The longest run of frames of a training frame whose state and action columns are all finite."""
    needed = [*resolve_state_columns(frame.columns, cfg), *resolve_action_columns(cfg),
              *(Q_COLUMNS if cfg.state_kind == "keypoints" else [])]  # keypoint state: from the axis-angle pose
    return longest_finite_run(frame, list(dict.fromkeys(needed)))


def trainable(stage: str, demo: str, task: str, trajectory: pd.DataFrame, object_state: Optional[pd.DataFrame],
              cfg: ChunkConfig, *, num_frames: int, meta_file: Optional[str] = None,
              video_demos: Iterable[str] = (), missing_video: Iterable[str] = ()) -> Check:
    """The verdict's `trainable` check of one demo (pipeline.quality.trainable_check) from its stored outputs: the
    gap-free run the fan-in would cut chunks from (both state kinds' columns), the objects it never saw, and the
    object-state rule against the task's registered demos with video (`video_demos`, `task_video`)."""
    columns = _object_columns_of(object_state)
    frame = training_frame(trajectory, object_state, columns)
    runs = [len(chunkable_run(frame, dataclasses.replace(cfg, state_kind=kind))) for kind in ("lowdim", "keypoints")]
    return trainable_check(stage, demo, task, run_frames=min(runs), horizon=cfg.horizon, num_frames=num_frames,
                           meta_file=meta_file, has_video=object_state is not None and not object_state.empty,
                           untriangulated=_untriangulated(object_state), video_demos=video_demos,
                           missing_video=list(missing_video))


def missing_video(raw_root, meta) -> list[str]:
    """The video files a demo lacks, one per camera without `video.mp4` or `frames/` (perception's own rule,
    pipeline.perception.video.camera_source): [] for a demo with video, every camera for one without (registration
    refuses a demo with video in some cameras only)."""
    ddir = demo_dir(raw_root, meta.embodiment, meta.demo_id)
    out = []
    for cam in meta.cameras:
        path = camera_dir(ddir, cam, meta.demo_id)
        try:
            camera_source(path, demo=meta.demo_id)
        except DataError:
            out.append(str(path / "video.mp4"))
    return out


def task_video(raw_root, task: str, demos: Optional[Iterable[tuple[str, str]]] = None) -> dict[str, list[str]]:
    """{demo: its missing video files ([] with video)} for the demos among `demos` ((embodiment, id) pairs: the
    registered ones; None: every demo folder of the raw tree) whose meta.json names `task`. A folder whose meta.json
    does not read is left out (registration refuses it). What the object-state rule reads
    (pipeline.quality.object_state_problem), at the verdict and where the fan-in reads it."""
    if demos is None:
        demos = [(kind, d) for kind in ("robot", "human") for d in list_demos(raw_root, kind)]
    out = {}
    for embodiment, demo in demos:
        try:
            meta = read_meta(raw_root, embodiment, demo)
        except DataError:
            continue
        if meta.task == task:
            out[demo] = missing_video(raw_root, meta)
    return out


def with_video(video: dict[str, list[str]]) -> list[str]:
    """The demos of a `task_video` table that have video."""
    return sorted(d for d, missing in video.items() if not missing)


def current_task_verdicts(task: str, demos: Iterable[DemoOutputs], *,
                          current_hashes: Optional[dict[str, str]] = None,
                          refused: Optional[dict[str, str]] = None,
                          video: Optional[dict[str, list[str]]] = None) -> list[DemoOutputs]:
    """The task's demos with their verdicts as they stand now: pipeline.quality.current_verdict with the folders'
    registration, when `current_hashes` is given, and the object-state rule (quality.current_object_state) against
    `video` (`task_video` of the task's registered demos; without it, the demos given whose outputs have object
    state stand for the demos with video, and a refusal is never lifted)."""
    demos = sorted(demos, key=lambda d: (d.embodiment != "robot", d.demo))
    rows = [d.verdict if "has_object_state" in d.verdict else  # a hand-made row: from the outputs given
            {**d.verdict, "has_object_state": d.object_state is not None and not d.object_state.empty} for d in demos]
    rows = [{"task": task, **row, "demo": d.demo} for d, row in zip(demos, rows)]
    if video is not None:
        video_demos = with_video(video)
    else:
        video_demos = [d.demo for d, row in zip(demos, rows) if bool(row.get("has_object_state"))]
    rows = [current_object_state(row, video_demos, missing_video=(video or {}).get(str(row["demo"]), ()),
                                 lift=video is not None) for row in rows]
    if current_hashes is not None:
        rows = [current_verdict(row, current_hash=current_hashes.get(d.demo), refused=(refused or {}).get(d.demo))
                for d, row in zip(demos, rows)]
    return [dataclasses.replace(d, verdict=row) for d, row in zip(demos, rows)]


def assemble_task_chunks(task: str, demos: Iterable[DemoOutputs], cfg: ChunkConfig, *,
                         current_hashes: Optional[dict[str, str]] = None,
                         refused: Optional[dict[str, str]] = None,
                         video: Optional[dict[str, list[str]]] = None) -> TaskChunks:
    """The task's chunks from its demos' stored outputs: every demo whose current verdict says usable (module
    docstring). A usable verdict the stored outputs contradict (made by older code or under another chunk config)
    is left out with a reason that says the verdict is out of date.""" 
    out = TaskChunks(task, None)
    usable: list[DemoOutputs] = []
    for d in current_task_verdicts(task, demos, current_hashes=current_hashes, refused=refused, video=video):
        v = d.verdict
        if d.embodiment == "human" and v.get("feasible") is not None and not pd.isna(v.get("feasible")):
            out.feasible[d.demo] = bool(v["feasible"])
        if not bool(v.get("usable")):
            out.excluded[d.demo] = str(v.get("reason") or "verdict: not usable")
        elif d.trajectory is None or d.trajectory.empty:
            out.excluded[d.demo] = refusal("the verdict says usable but no trajectory is stored", demo=d.demo,
                                           file=TRAJECTORY_ASSET[d.embodiment], field="trajectory")
        else:
            usable.append(d)
    out.object_columns = sorted(set().union(*(_object_columns_of(d.object_state) for d in usable)))
    parts = []
    for d in usable:
        missing = sorted(set(out.object_columns) - set(_object_columns_of(d.object_state)))
        run = chunkable_run(training_frame(d.trajectory, d.object_state, out.object_columns), cfg) if not missing \
            else None
        if run is None or len(run) < cfg.horizon:  # only a verdict made by older code or another chunk config
            why = f"object columns {missing} missing" if missing else \
                f"longest gap-free run is {len(run)} frames (< horizon {cfg.horizon})"
            out.excluded[d.demo] = refusal(f"the verdict says usable but {why}: the verdict is out of date "
                                           f"(materialize it again)", demo=d.demo, file=VERDICT_ASSET[d.embodiment],
                                           field="usable")
            continue
        parts.append(build_chunks(run, cfg, source=d.demo))
    out.chunks = concat_chunks(parts) if parts else None
    return out


def task_verdict_rows(store, task: str, embodiment: str, ids: Iterable[str],
                      columns: Optional[list[str]] = None) -> list[dict]:
    """The stored verdict rows of `task`'s demos among `ids` (one embodiment), read as one filtered dataset."""
    verdicts = store.dataset(VERDICT_ASSET[embodiment], ids)
    if verdicts is None:
        return []
    if columns is not None:  # those it has: a verdict written before a column was added reads without it
        columns = [c for c in columns if c in verdicts.schema.names]
    return verdicts.to_table(filter=pads.field("task") == task, columns=columns).to_pylist()


def registrations(raw_root, demos: Iterable[tuple[str, str]]) -> tuple[dict[str, str], dict[str, str]]:
    """(demo -> content hash of its raw folder, demo -> why registration refuses it now) for (embodiment, demo)
    pairs: the registry's own rules (pipeline.io.registry.scan_demos), id clashes and refused sessions included."""
    hashes, refused = {}, {}
    for (_, demo), result in registry.scan_demos(raw_root, demos).items():
        if isinstance(result, registry.RawEntry):
            hashes[demo] = result.content_hash
        elif (Path(raw_root) / result.kind / demo).is_dir():
            refused[demo] = result.message
    return hashes, refused


def _registry_now(raw_root, task: str, demos: list[DemoOutputs], human_ids: list[str], robot_ids: list[str]):
    """(hashes, refused, video) for `current_task_verdicts`: None each without a raw tree; else the registration of
    the task's demos with verdicts (`registrations`) and the video of every registered demo of the task
    (`task_video` over the given ids, less those refused now; only read when some demo lacks object state, the
    only demos the rule judges)."""
    if raw_root is None:
        return None, None, None
    hashes, refused = registrations(raw_root, [(d.embodiment, d.demo) for d in demos])
    video = None
    if any(not bool(d.verdict.get("has_object_state")) for d in demos):
        video = task_video(raw_root, task, [(e, d) for e, ids in (("robot", robot_ids), ("human", human_ids))
                                            for d in ids if d not in refused])
    return hashes, refused, video


def load_task_demos(store, task: str, human_ids: Iterable[str], robot_ids: Iterable[str],
                    raw_root=None) -> list[DemoOutputs]:
    """The stored per-demo outputs of `task`'s demos among the given ids (an OutputStore, pipeline.io.store), with
    their current verdicts (`current_task_verdicts`; with `raw_root`, the folders' registration now).

    Only the small verdict rows are read for every demo; trajectories and object state only for the usable ones."""
    human_ids, robot_ids = list(human_ids), list(robot_ids)
    demos = [DemoOutputs(row["demo"], embodiment, row, None, None)
             for embodiment, ids in (("robot", robot_ids), ("human", human_ids))
             for row in task_verdict_rows(store, task, embodiment, ids)]
    hashes, refused, video = _registry_now(raw_root, task, demos, human_ids, robot_ids)
    out = []
    for d in current_task_verdicts(task, demos, current_hashes=hashes, refused=refused, video=video):
        if bool(d.verdict.get("usable")):
            traj_asset, obj_asset = TRAJECTORY_ASSET[d.embodiment], OBJECT_STATE_ASSET[d.embodiment]
            d.trajectory = store.read_frame(traj_asset, d.demo) if store.exists(traj_asset, d.demo) else None
            d.object_state = store.read_frame(obj_asset, d.demo) if store.exists(obj_asset, d.demo) else None
        out.append(d)
    return out


MANIFEST_COLUMNS = ["demo", "embodiment", "usable", "reason", "outputs_sha256"]


def task_manifest(store, task: str, human_ids: Iterable[str], robot_ids: Iterable[str],
                  raw_root=None) -> pd.DataFrame:
    """One row per demo of `task` among the given ids: its current verdict (usable and reason, as the fan-in reads
    them: `load_task_demos`, with the folders' registration when `raw_root` is given) and a sha256 over the stored
    bytes of every per-demo output the fan-in reads (verdict, trajectory, object state and masked images,
    feasibility replay).

    Its content changes when, and only when, one of *this task's* demos changes (or joins, or leaves, or is refused
    by registration), so the fan-in's lineage can hang off it instead of off every demo of every task."""
    columns = ["demo", "task", "usable", "reason", "raw_hash", "has_object_state", "checks"]
    human_ids, robot_ids = list(human_ids), list(robot_ids)
    demos = [DemoOutputs(row["demo"], embodiment, row, None, None)
             for embodiment, ids in (("robot", robot_ids), ("human", human_ids))
             for row in task_verdict_rows(store, task, embodiment, ids, columns=columns)]
    hashes, refused, video = _registry_now(raw_root, task, demos, human_ids, robot_ids)
    rows = []
    for d in current_task_verdicts(task, demos, current_hashes=hashes, refused=refused, video=video):
        outputs = [VERDICT_ASSET[d.embodiment], TRAJECTORY_ASSET[d.embodiment], OBJECT_STATE_ASSET[d.embodiment],
                   observations_asset(d.embodiment)] + ([FEASIBILITY_ASSET] if d.embodiment == "human" else [])
        digest = hashlib.sha256()
        for asset in outputs:
            if store.exists(asset, d.demo):
                digest.update(f"{asset}\0".encode())
                digest.update(store.asset_path(asset, d.demo).read_bytes())
        rows.append({"demo": d.demo, "embodiment": d.embodiment, "usable": bool(d.verdict["usable"]),
                     "reason": str(d.verdict["reason"] or ""), "outputs_sha256": digest.hexdigest()})
    table = pd.DataFrame(rows, columns=MANIFEST_COLUMNS).sort_values(["embodiment", "demo"], kind="stable")
    return table.reset_index(drop=True)


def manifest_version(manifest: pd.DataFrame, code_version: str = "") -> str:
    """A short content hash of a task manifest (its data version in the asset graph)."""
    text = manifest[MANIFEST_COLUMNS].to_csv(index=False)
    return hashlib.sha256(f"{code_version}\0{text}".encode()).hexdigest()[:32]


def task_chunks_from_store(store, raw_root, task: str, human_ids: Iterable[str], robot_ids: Iterable[str],
                           cfg: ChunkConfig) -> TaskChunks:
    """The fan-in as the asset graph and the bench run it: stored per-demo outputs -> the task's chunks."""
    return assemble_task_chunks(task, load_task_demos(store, task, human_ids, robot_ids, raw_root), cfg)


def stored_images(store, chunks: ChunkSet, size: int) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """{demo: (T, 3 * cameras, size, size) uint8} from the masked images the per-demo perception stage stored, for
    the demos of `chunks`; and demo -> why it has none."""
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
    (pipeline.learning.image_chunks); None keeps the pose actions."""
    images, missing = stored_images(store, chunks, size)
    usable = chunks.select_demos(images)
    if len(usable.robot()) == 0 or len(usable.human()) == 0:
        return None, missing
    return image_chunks_like(usable, images, rig), missing


RIG_ASSET = "camera_rig"


def store_rig(store):
    """The calibrated rig of the store's one calibration session (camera_rig/<session>.json). Image-space tracks
    are pixels of one fixed rig, so a store with several sessions is refused."""
    folder = store.folder(RIG_ASSET)
    sessions = sorted(p.name[: -len(".json")] for p in folder.iterdir() if p.name.endswith(".json")) \
        if folder.exists() else []
    if len(sessions) != 1:
        raise DataError(f"track actions need exactly one calibration session in the store, found {sessions}",
                        path=str(folder), field=RIG_ASSET)
    path = store.asset_path(RIG_ASSET, sessions[0], ".json")
    return rig_from_json(store.read_json(RIG_ASSET, sessions[0]), str(path))
