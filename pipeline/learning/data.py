"""Action chunks from unified trajectories (pipeline/schema.py).

A chunk, as in Diffusion Policy, is a window of H frames starting at `idx`:
    obs     = s[idx : idx + n_obs_steps]                 (the current step is t = idx + n_obs_steps - 1)
    actions = a[idx : idx + H],  a_t = q_{t+1}          (executed: actions[n_obs_steps-1 : +n_action_steps])
Episodes are padded by repeating their first state (n_obs_steps - 1 frames before) and last
state (n_action_steps - 1 frames after), exactly like Diffusion Policy's SequenceSampler.
The last frame's action repeats its own q (the arm holds still after the demo ends).
Keypoint chunks (ChunkConfig(state_kind="keypoints"), Point Policy): the state is end-effector and object
points, and the action a_t is the three gripper points of q_{t+1} plus its gripper (pipeline.learning.points;
executed through a Kabsch fit back to a TCP pose).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional, Sequence, Union

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import torch
from scipy.spatial.transform import Rotation

from pipeline.errors import DataError
from pipeline.geometry.retarget import rot6d_from_matrix
from pipeline.learning.learning_config import ChunkConfig
from pipeline.learning.points import KEYPOINT_COLUMNS, keypoint_rows, poses_from_columns
from pipeline.schema import EE_POS, EE_ROT6D, EE_ROTVEC, GRIPPER, GRIPPER_WIDTH, Q_COLUMNS

OBJECT_COLUMN = re.compile(r"^obj_(.+)_(x|y|z)$")
EMBODIMENT_LABEL = {"robot": 1, "human": 0}
# End-effector keypoints for the pointpolicy state, in the gripper frame (metres).
FINGER_OPEN_WIDTH = 0.08
WRIST_OFFSET = np.array([0.0, 0.0, -0.10])


@dataclass
class ChunkSet:
    """A batch of chunks. Tensors are float32 on CPU; `is_robot` is the classifier label."""
    obs: torch.Tensor  # (N, n_obs_steps, *obs_shape)
    actions: torch.Tensor  # (N, H, action_dim), clean A_t
    is_robot: torch.Tensor  # (N,) bool
    demo: np.ndarray  # (N,) demo ids (str)
    frame: np.ndarray  # (N,) frame index of the current step t (clamped into the episode)
    state_columns: list[str] = field(default_factory=list)
    action_columns: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def obs_shape(self) -> tuple[int, ...]:
        return tuple(self.obs.shape[2:])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[2])

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[1])

    def subset(self, mask_or_index: Union[np.ndarray, torch.Tensor]) -> "ChunkSet":
        index = torch.as_tensor(np.asarray(mask_or_index))
        if index.dtype == torch.bool:
            index = torch.nonzero(index, as_tuple=False).flatten()
        np_index = index.numpy()
        return ChunkSet(self.obs[index], self.actions[index], self.is_robot[index], self.demo[np_index],
                        self.frame[np_index], list(self.state_columns), list(self.action_columns))

    def demos(self, embodiment: Optional[str] = None) -> list[str]:
        if embodiment is None:
            return sorted(set(self.demo.tolist()))
        want = embodiment == "robot"
        return sorted(set(self.demo[self.is_robot.numpy() == want].tolist()))

    def select_demos(self, demo_ids: Iterable[str]) -> "ChunkSet":
        return self.subset(np.isin(self.demo, np.asarray(sorted(set(demo_ids)), dtype=object)))

    def robot(self) -> "ChunkSet":
        return self.subset(self.is_robot)

    def human(self) -> "ChunkSet":
        return self.subset(~self.is_robot)

    # --- Arrow form: one row per chunk (demo, embodiment, frame, feasible, obs, actions flattened) -----------

    def to_arrow(self, feasible: Optional[dict] = None):
        """Columns demo, embodiment, frame, feasible, obs and actions (flattened float32 lists); the schema
        metadata key b"xdiff" holds the shapes and the state/action column names."""
        n, feasible = len(self), feasible or {}
        obs = self.obs.reshape(n, -1).numpy().astype(np.float32)
        actions = self.actions.reshape(n, -1).numpy().astype(np.float32)
        is_robot = self.is_robot.numpy()
        table = pa.table({
            "demo": pa.array(self.demo.astype(str)),
            "embodiment": pa.array(np.where(is_robot, "robot", "human")),
            "frame": pa.array(self.frame.astype(np.int64)),
            "feasible": pa.array([bool(r) or bool(feasible.get(str(d), False)) for r, d in zip(is_robot, self.demo)]),
            "obs": pa.FixedSizeListArray.from_arrays(pa.array(obs.ravel()), obs.shape[1]),
            "actions": pa.FixedSizeListArray.from_arrays(pa.array(actions.ravel()), actions.shape[1]),
        })
        meta = {"obs_shape": list(self.obs.shape[1:]), "action_shape": list(self.actions.shape[1:]),
                "state_columns": list(self.state_columns), "action_columns": list(self.action_columns)}
        return table.replace_schema_metadata({ARROW_META_KEY: json.dumps(meta).encode()})

    @classmethod
    def from_arrow(cls, table) -> "ChunkSet":
        if table.schema.metadata is None or ARROW_META_KEY not in table.schema.metadata:
            raise DataError("not a chunk table (no xdiff schema metadata)", field="schema")
        meta = json.loads(table.schema.metadata[ARROW_META_KEY])
        n = table.num_rows

        def dense(name: str, shape: list[int]) -> torch.Tensor:
            flat = table.column(name).combine_chunks().flatten().to_numpy(zero_copy_only=False)
            return torch.from_numpy(np.asarray(flat, dtype=np.float32).reshape(n, *shape).copy())

        return cls(obs=dense("obs", meta["obs_shape"]), actions=dense("actions", meta["action_shape"]),
                   is_robot=torch.from_numpy(np.asarray(table.column("embodiment").to_pylist()) == "robot"),
                   demo=np.asarray(table.column("demo").to_pylist(), dtype=object),
                   frame=np.asarray(table.column("frame").to_numpy(), dtype=np.int64),
                   state_columns=meta["state_columns"], action_columns=meta["action_columns"])


ARROW_META_KEY = b"xdiff"


def feasible_demos_of(table) -> list[str]:
    """Human demos marked feasible in a chunk table's `feasible` column (the filtered method's D_H+)."""
    demos = np.asarray(table.column("demo").to_pylist(), dtype=object)
    human = np.asarray(table.column("embodiment").to_pylist()) == "human"
    ok = np.asarray(table.column("feasible").to_pylist(), dtype=bool)
    return sorted(set(demos[human & ok].tolist()))


def concat_chunks(parts: Sequence[ChunkSet]) -> ChunkSet:
    if not parts:
        raise ValueError("nothing to concatenate")
    first = parts[0]
    for p in parts[1:]:
        if p.state_columns != first.state_columns or p.action_columns != first.action_columns:
            raise DataError("chunk sets have different columns", field="state_columns")
    return ChunkSet(torch.cat([p.obs for p in parts]), torch.cat([p.actions for p in parts]),
                    torch.cat([p.is_robot for p in parts]), np.concatenate([p.demo for p in parts]),
                    np.concatenate([p.frame for p in parts]), list(first.state_columns),
                    list(first.action_columns))


def object_columns(columns: Iterable[str]) -> list[str]:
    """obj_<name>_<x|y|z> columns, sorted by object then axis."""
    found = [c for c in columns if OBJECT_COLUMN.match(c)]
    return sorted(found, key=lambda c: (OBJECT_COLUMN.match(c).group(1), OBJECT_COLUMN.match(c).group(2)))


def q_columns(rotation: str = "rot6d") -> list[str]:
    """The pose + gripper columns a policy acts in: 6D rotation (continuous) or the schema's q_t."""
    if rotation == "rot6d":
        return [*EE_POS, *EE_ROT6D, GRIPPER]
    if rotation == "rotvec":
        return list(Q_COLUMNS)
    raise ValueError(f"unknown rotation {rotation!r}; expected 'rot6d' or 'rotvec'")


def resolve_action_columns(cfg: ChunkConfig) -> list[str]:
    return list(cfg.action_columns) if cfg.action_columns is not None else q_columns(cfg.rotation)


def resolve_state_columns(columns: Iterable[str], cfg: ChunkConfig) -> list[str]:
    """The low-dim state columns: cfg.state_columns, or the q columns of cfg.rotation plus every object column; with
    cfg.measured_width (bench v5) the measured finger width right after the binary gripper (`with_measured_width`)."""
    columns = list(columns)
    cols = list(cfg.state_columns) if cfg.state_columns is not None else [*q_columns(cfg.rotation),
                                                                            *object_columns(columns)]
    return with_measured_width(cols) if cfg.measured_width else cols


def with_measured_width(state_columns: Iterable[str]) -> list[str]:
    """State columns with the measured finger width (GRIPPER_WIDTH) right after the binary GRIPPER column (at the
    end where there is none), added once: the order `runtime.observer.measured_width_state_columns` gives a rollout."""
    cols = [c for c in state_columns if c != GRIPPER_WIDTH]
    at = cols.index(GRIPPER) + 1 if GRIPPER in cols else len(cols)
    return [*cols[:at], GRIPPER_WIDTH, *cols[at:]]


def keypoint_state(frame: pd.DataFrame) -> tuple[np.ndarray, list[str]]:
    """Point-Policy-style state: three end-effector points, gripper, then object points.

    Points (base frame): the two fingertips at +-width/2 along the gripper's y axis and a wrist
    point 10 cm back along its approach axis. Width comes from the binary gripper state.
    """
    # pandas 3 hands out read-only views; scipy's Cython rotation code needs writable buffers.
    pos = np.array(frame[EE_POS].to_numpy(np.float64))
    rot = Rotation.from_rotvec(np.array(frame[EE_ROTVEC].to_numpy(np.float64))).as_matrix()
    grip = np.array(frame[GRIPPER].to_numpy(np.float64))
    half = 0.5 * FINGER_OPEN_WIDTH * (1.0 - grip)
    y_axis = rot[:, :, 1]
    tip_a = pos + half[:, None] * y_axis
    tip_b = pos - half[:, None] * y_axis
    wrist = pos + rot @ WRIST_OFFSET
    obj_cols = object_columns(frame.columns)
    names = [f"kp_{p}_{a}" for p in ("tip_a", "tip_b", "wrist") for a in "xyz"] + [GRIPPER] + obj_cols
    values = np.concatenate([tip_a, tip_b, wrist, grip[:, None], frame[obj_cols].to_numpy(np.float64)], axis=1)
    return values, names


def keypoint_actions(q: np.ndarray, columns: Sequence[str]) -> np.ndarray:
    """(T, D) pose + gripper rows named by `columns` -> (T, 10) Point Policy actions: the three gripper points of
    each pose (pipeline.learning.points: fixed geometry, so a Kabsch fit recovers the pose) and the gripper."""
    return keypoint_rows(poses_from_columns(q, columns), q[:, list(columns).index(GRIPPER)])


def with_rot6d(frame: pd.DataFrame) -> pd.DataFrame:
    """`frame` with the 6D rotation columns derived from the axis-angle ones where they are missing."""
    if all(c in frame.columns for c in EE_ROT6D) or not all(c in frame.columns for c in EE_ROTVEC):
        return frame


    rot = Rotation.from_rotvec(np.array(frame[EE_ROTVEC].to_numpy(np.float64))).as_matrix()
    out = frame.copy()
    out[EE_ROT6D] = rot6d_from_matrix(rot)
    return out


def _check_columns(frame: pd.DataFrame, needed: Sequence[str], source: Optional[str]) -> None:
    for col in needed:
        if col not in frame.columns:
            raise DataError("column is missing", path=source, field=col)


def build_chunks(frame: pd.DataFrame, cfg: Optional[ChunkConfig] = None, *,
                 source: Optional[str] = None) -> ChunkSet:
    """Cut every demo of a unified-trajectory table into chunks.

    frame: one row per (demo, frame) with at least demo, embodiment, frame, q_t columns
        (the q columns of cfg.rotation), the chosen state columns and optional obj_<name>_<x|y|z> columns.
    cfg: horizon / n_obs_steps / n_action_steps / columns / state kind.
    source: file name used in error messages.
    Raises DataError naming the demo and field for missing columns, NaNs, unknown embodiments,
    an embodiment that changes inside a demo, or duplicate frames.
    """
    cfg = cfg or ChunkConfig()
    cfg.validate()
    if cfg.state_kind == "image":
        raise DataError("image states are not built from tables; pass an image ChunkSet", field="state_kind")
    action_cols = resolve_action_columns(cfg)
    out_action_cols = [*KEYPOINT_COLUMNS, GRIPPER] if cfg.state_kind == "keypoints" else action_cols
    frame = with_rot6d(frame)
    _check_columns(frame, ["demo", "embodiment", "frame", *action_cols], source)
    if cfg.state_kind == "lowdim":
        state_cols = resolve_state_columns(frame.columns, cfg)
        _check_columns(frame, state_cols, source)
    else:
        _check_columns(frame, [*EE_POS, *EE_ROTVEC, GRIPPER], source)
        state_cols = None
    if len(frame) == 0:
        raise DataError("trajectory table is empty", path=source, field="demo")

    pad_before, pad_after, horizon = cfg.n_obs_steps - 1, cfg.n_action_steps - 1, cfg.horizon
    obs_parts, act_parts, robot_parts, demo_parts, frame_parts = [], [], [], [], []
    names: list[str] = []
    for demo_id, episode in frame.groupby("demo", sort=True):
        demo_id = str(demo_id)
        episode = episode.sort_values("frame", kind="stable")
        kinds = episode["embodiment"].unique()
        if len(kinds) != 1:
            raise DataError(f"embodiment changes inside the demo: {sorted(map(str, kinds))}", path=source,
                            demo=demo_id, field="embodiment")
        kind = str(kinds[0])
        if kind not in EMBODIMENT_LABEL:
            raise DataError(f"unknown embodiment {kind!r}", path=source, demo=demo_id, field="embodiment")
        if episode["frame"].duplicated().any():
            raise DataError("duplicate frame numbers", path=source, demo=demo_id, field="frame")
        if cfg.state_kind == "lowdim":
            states, names = episode[state_cols].to_numpy(np.float64), state_cols
        else:
            states, names = keypoint_state(episode)
        q = episode[action_cols].to_numpy(np.float64)
        if cfg.state_kind == "keypoints":  # Point Policy: the actions are future gripper points too
            q = keypoint_actions(q, action_cols)
        for values, cols in ((states, names), (q, out_action_cols)):
            bad = ~np.isfinite(values)
            if bad.any():
                col = cols[int(np.nonzero(bad.any(axis=0))[0][0])]
                raise DataError("non-finite value", path=source, demo=demo_id, field=col)
        length = len(episode)
        actions = np.concatenate([q[1:], q[-1:]], axis=0)  # a_t = q_{t+1}; last frame holds still
        starts = np.arange(-pad_before, max(length - horizon + pad_after, -pad_before) + 1)
        obs_index = np.clip(starts[:, None] + np.arange(cfg.n_obs_steps)[None], 0, length - 1)
        act_index = np.clip(starts[:, None] + np.arange(horizon)[None], 0, length - 1)
        obs_parts.append(states[obs_index])
        act_parts.append(actions[act_index])
        robot_parts.append(np.full(len(starts), EMBODIMENT_LABEL[kind] == 1))
        demo_parts.append(np.full(len(starts), demo_id, dtype=object))
        frame_parts.append(episode["frame"].to_numpy()[obs_index[:, -1]])
    return ChunkSet(
        obs=torch.from_numpy(np.concatenate(obs_parts).astype(np.float32)),
        actions=torch.from_numpy(np.concatenate(act_parts).astype(np.float32)),
        is_robot=torch.from_numpy(np.concatenate(robot_parts)),
        demo=np.concatenate(demo_parts),
        frame=np.concatenate(frame_parts).astype(np.int64),
        state_columns=list(names),
        action_columns=list(out_action_cols),
    )


def chunks_from_parquet(source, cfg: Optional[ChunkConfig] = None, *,
                        demos: Optional[Iterable[str]] = None) -> ChunkSet:
    """Chunks from Parquet: a path, a list of paths, a folder, or a pyarrow.dataset.Dataset.

    demos: keep only these demo ids (e.g. one split). Missing or unreadable files raise DataError
    naming the file.
    """
    if isinstance(source, ds.Dataset):
        dataset, label = source, "<pyarrow dataset>"
    else:
        paths = [Path(source)] if isinstance(source, (str, Path)) else [Path(p) for p in source]
        if not paths:
            raise DataError("no Parquet files given", field="source")
        for p in paths:
            if not p.exists():
                raise DataError("file is missing", path=p)
        label = str(paths[0]) if len(paths) == 1 else f"{paths[0]} (+{len(paths) - 1} more)"
        try:
            dataset = ds.dataset([str(p) for p in paths] if len(paths) > 1 or paths[0].is_file()
                                 else str(paths[0]), format="parquet")
        except Exception as exc:  # pyarrow raises several types for corrupt files
            raise DataError(f"cannot read Parquet: {exc}", path=label) from exc
    filt = None
    if demos is not None:
        filt = ds.field("demo").isin(sorted(set(map(str, demos))))
    try:
        frame = dataset.to_table(filter=filt).to_pandas()
    except Exception as exc:
        raise DataError(f"cannot read Parquet: {exc}", path=label) from exc
    return build_chunks(frame, cfg, source=label)
