"""The training-chunk table: a ChunkSet as one Arrow/Parquet row per chunk.

Columns: demo, embodiment, frame, feasible, obs (flattened float32 list), actions (flattened).
The schema metadata key b"xdiff" holds the shapes and the state/action column names.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import torch

from pipeline.learning.data import ChunkSet

META_KEY = b"xdiff"


def chunks_to_table(chunks: ChunkSet, feasible: dict[str, bool], n_obs_steps: int) -> pa.Table:
    n = len(chunks)
    obs = chunks.obs.reshape(n, -1).numpy().astype(np.float32)
    actions = chunks.actions.reshape(n, -1).numpy().astype(np.float32)
    is_robot = chunks.is_robot.numpy()
    table = pa.table({
        "demo": pa.array(chunks.demo.astype(str)),
        "embodiment": pa.array(np.where(is_robot, "robot", "human")),
        "frame": pa.array(chunks.frame.astype(np.int64)),
        "feasible": pa.array([bool(r) or feasible.get(str(d), False) for r, d in zip(is_robot, chunks.demo)]),
        "obs": pa.FixedSizeListArray.from_arrays(pa.array(obs.ravel()), obs.shape[1]),
        "actions": pa.FixedSizeListArray.from_arrays(pa.array(actions.ravel()), actions.shape[1]),
    })
    meta = {"obs_shape": list(chunks.obs.shape[1:]), "action_shape": list(chunks.actions.shape[1:]),
            "n_obs_steps": n_obs_steps, "state_columns": list(chunks.state_columns),
            "action_columns": list(chunks.action_columns)}
    return table.replace_schema_metadata({META_KEY: json.dumps(meta).encode()})


def table_to_chunks(table: pa.Table) -> ChunkSet:
    meta = json.loads(table.schema.metadata[META_KEY])
    n = table.num_rows

    def dense(name: str, shape: list[int]) -> torch.Tensor:
        flat = table.column(name).combine_chunks().flatten().to_numpy(zero_copy_only=False)
        return torch.from_numpy(np.asarray(flat, dtype=np.float32).reshape(n, *shape).copy())

    return ChunkSet(
        obs=dense("obs", meta["obs_shape"]), actions=dense("actions", meta["action_shape"]),
        is_robot=torch.from_numpy(np.asarray(table.column("embodiment").to_pylist()) == "robot"),
        demo=np.asarray(table.column("demo").to_pylist(), dtype=object),
        frame=np.asarray(table.column("frame").to_numpy(), dtype=np.int64),
        state_columns=meta["state_columns"], action_columns=meta["action_columns"])


def feasible_demos(table: pa.Table) -> list[str]:
    demos = np.asarray(table.column("demo").to_pylist(), dtype=object)
    human = np.asarray(table.column("embodiment").to_pylist()) == "human"
    ok = np.asarray(table.column("feasible").to_pylist(), dtype=bool)
    return sorted(set(demos[human & ok].tolist()))
