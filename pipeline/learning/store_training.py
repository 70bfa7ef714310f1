"""Train from the store: the one path from a task's stored fan-in to a trained policy, which the `policy_<method>`
assets, the bench (pipeline.eval.bench.train_job) and `xdiff train` (pipeline.learning.distributed) call.

    trained = train_from_store(store, run_cfg, "xdiffusion", "push_plate", nproc=1)
    trained.result.policy.save(folder)

It reads the method's chunk table (`training_chunks` or `keypoint_chunks`) and the feasible human demos recorded in
it, k* (`kstar_annotations`) for methods that need it, swaps in the stored masked images for the image method
(dataset.image_state_chunks), takes the method's TrainConfig from the run config, then calls training.train_method
(one process or torchrun). A caller that already holds an input (the bench's in-memory fan-in and per-seed k*, the
asset's loaded kstar_annotations) passes it instead of having it read again.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import pandas as pd

from pipeline.errors import DataError
from pipeline.learning.data import ChunkSet, feasible_demos_of
from pipeline.learning.dataset import image_state_chunks, store_rig
from pipeline.learning.kstar import KStarResult
from pipeline.learning.learning_config import TrainConfig
from pipeline.learning.methods import METHOD_TABLE
from pipeline.learning.policy import record_image_sizes
from pipeline.learning.training import TrainResult, train_method

KSTAR_ASSET = "kstar_annotations"


@dataclass
class StoreTraining:
    result: Optional[TrainResult]  # None: the image method found no robot and human demos with stored images
    chunks: Optional[ChunkSet]  # what it trained on (the image method: the image-state chunks)
    demos_without_images: Optional[dict[str, str]] = None  # the image method: demo -> why it has no images
    reason: str = ""  # why result is None


def _require(store, asset: str, task: str) -> None:
    if not store.exists(asset, task):
        raise DataError(f"{asset} of task {task!r} is not in the store (materialize the training group first)",
                        path=str(store.asset_path(asset, task)), field=asset)


def train_from_store(store, run_cfg, method: str, task: str, *, seed: Optional[int] = None,
                     train_cfg: Optional[TrainConfig] = None, nproc: int = 1, chunks: Optional[ChunkSet] = None,
                     feasible: Optional[dict] = None, kstar=None, rig=None, image_size: Optional[int] = None,
                     on_chunks: Optional[Callable[[ChunkSet], None]] = None, **train_kwargs) -> StoreTraining:
    """Train `method` on `task` from the output store `store` (an OutputStore) with the run config `run_cfg`.

    chunks, feasible: the method's chunk table (low-dim for the image method) and human demo -> feasible, when the
        caller holds them (default: read from the store's spec.chunk_table/<task>);
    kstar: a KStarResult or its frame (default, for methods that need it: the store's kstar_annotations/<task>);
    rig: the image method's calibrated rig (default: store_rig(store)); image_size: its image side (default:
        run_cfg.perception.policy_image_size);
    train_cfg: default run_cfg.train_config(method, seed); on_chunks: called with the chunks before training;
    nproc and train_kwargs (snapshot_steps, checkpoint_path, resume_from, job_dir, timeout, env): train_method's."""
    if method not in METHOD_TABLE:
        raise ValueError(f"unknown method {method!r}; one of {sorted(METHOD_TABLE)}")
    spec = METHOD_TABLE[method]
    if chunks is None:
        _require(store, spec.chunk_table, task)
    if spec.needs_kstar and kstar is None:
        _require(store, KSTAR_ASSET, task)
    if chunks is None:
        table = store.read_table(spec.chunk_table, task)
        chunks, feasible = ChunkSet.from_arrow(table), {d: True for d in feasible_demos_of(table)}
    feasible = dict(feasible or {})
    missing = None
    if spec.state_kind == "image":
        chunks, missing = image_state_chunks(store, chunks, int(image_size or run_cfg.perception.policy_image_size),
                                             rig=store_rig(store) if rig is None else rig)
        if chunks is None:
            return StoreTraining(None, None, missing, f"no robot and human demos with stored masked images "
                                                      f"({len(missing)} demo(s) without)")
    if spec.needs_kstar:
        if kstar is None:
            kstar = store.read_frame(KSTAR_ASSET, task)
        if isinstance(kstar, pd.DataFrame):
            kstar = KStarResult.from_frame(kstar)
    else:
        kstar = None
    tc = run_cfg.train_config(method, seed) if train_cfg is None else train_cfg
    if on_chunks is not None:
        on_chunks(chunks)
    result = train_method(chunks, tc, kstar=kstar, feasible=feasible, nproc=nproc, **train_kwargs)
    if spec.state_kind == "image":
        record_image_sizes(result.policy, run_cfg.perception.stored_image_size)
    return StoreTraining(result, chunks, missing)
