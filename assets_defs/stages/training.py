"""Fan-in assets, one partition per task, over every demo of that task:
training_chunks -> embodiment_classifier -> kstar_annotations -> policy_<method>."""

import dagster as dg
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import torch

from assets_defs.checkpoints import Checkpoint, unflatten
from assets_defs.plots import plot_metadata
from assets_defs.raw import human_demos, robot_demos, tasks
from assets_defs.settings import TrainingSettings
from assets_defs.stages.chunk_table import chunks_to_table, feasible_demos, table_to_chunks
from assets_defs.stages.common import check_result, data_errors_as_failures
from assets_defs.stages.quality import longest_finite_run, trajectory_ok, trajectory_problems
from assets_defs.storage import OutputStore
from pipeline.learning.classifier import ClassifierResult, EmbodimentClassifier, train_classifier
from dagster._core.storage.asset_check_execution_record import (COMPLETED_ASSET_CHECK_EXECUTION_RECORD_STATUSES,
                                                                AssetCheckExecutionRecordStatus)

from pipeline.learning.config import (ChunkConfig, ClassifierConfig, DiffusionConfig, EncoderConfig, KStarConfig,
                                      OptimConfig, TrainConfig, UNetConfig, from_dict, to_dict)
from pipeline.learning.data import build_chunks, concat_chunks, resolve_action_columns, resolve_state_columns, with_rot6d
from pipeline.learning.kstar import annotate_kstar
from pipeline.learning.normalizer import ChunkNormalizer
from pipeline.learning.training import train_policy
from pipeline.schema import Q_COLUMNS

MISSING: dict[str, str] = {}
ASSETS: list = []
MIN_FEASIBLE_RATE = 0.1
# The chunking every fan-in asset uses: the learning core's defaults (6D rotation for actions and q_t).
CHUNK_CONFIG = ChunkConfig()
# The policy methods that train from the low-dimensional chunk table.
LOWDIM_METHODS = ("robot_only", "naive", "filtered", "xdiffusion", "demodiffusion", "pointpolicy")
# ... and the one that trains on the stored masked images (image state, naive co-training).
IMAGE_METHODS = ("motiontracks",)
POLICY_METHODS = (*LOWDIM_METHODS, *IMAGE_METHODS)

_HUMAN_TRAJ = "retargeted_trajectory"
_ROBOT_TRAJ = "robot_trajectory"


def _demo_check_assets():
    """The per-demo assets (human and robot chains) that carry blocking checks."""
    from assets_defs.stages import robot as _robot

    return [a for a in [*_human.ASSETS, *_robot.ASSETS]
            if isinstance(a.partitions_def, dg.DynamicPartitionsDefinition)
            and a.partitions_def.name in (human_demos.name, robot_demos.name)
            and any(spec.blocking for spec in a.check_specs)]


def _check_results_by_materialization(storage, check_key: dg.AssetCheckKey) -> dict:
    """Completed evaluations of one check, keyed by the storage id (and run id) of the materialization each one
    checked, newest first. (Dagster 1.13 records a non-partitioned check's result without the partition, so
    a result is tied to its demo through the materialization it targeted.)"""
    by_target: dict = {}
    cursor = None
    while True:
        page = storage.get_asset_check_execution_history(
            check_key, limit=1000, cursor=cursor, status=set(COMPLETED_ASSET_CHECK_EXECUTION_RECORD_STATUSES))
        for record in page:
            evaluation = record.evaluation
            target = evaluation.target_materialization_data if evaluation is not None else None
            by_target.setdefault(("storage", target.storage_id) if target else ("run", record.run_id), record)
            by_target.setdefault(("run", record.run_id), record)
        if len(page) < 1000:
            return by_target
        cursor = page[-1].id


def blocked_demos(instance: dg.DagsterInstance, demos: dict[str, list[str]]) -> dict[str, str]:
    """Demo -> why it is blocked: a per-demo blocking check (keypoint_coverage, trajectory_jumps, ...) failed,
    with ERROR severity, on the demo's *latest* materialization of the checked asset.

    demos: partitions-definition name (human_demos / robot_demos) -> demo ids. This reads the stored
    check results, not the current run's, so a demo stopped by a check stays out of training in every
    later run (e.g. "materialize unsynced" re-running its downstream steps), until the checked asset is
    re-materialized (new raw data, new code) and the check passes.
    """
    from dagster._core.storage.event_log.base import AssetRecordsFilter

    out: dict[str, str] = {}
    for assets_def in _demo_check_assets():
        ids = demos.get(assets_def.partitions_def.name, [])
        for spec in assets_def.check_specs:
            if not spec.blocking or not ids:
                continue
            results = _check_results_by_materialization(instance.event_log_storage, spec.key)
            if not any(r.status == AssetCheckExecutionRecordStatus.FAILED for r in results.values()):
                continue
            for demo in ids:
                if demo in out:
                    continue
                latest = instance.fetch_materializations(
                    AssetRecordsFilter(asset_key=spec.asset_key, asset_partitions=[demo]), limit=1).records
                if not latest:
                    continue
                record = results.get(("storage", latest[0].storage_id)) or results.get(("run", latest[0].run_id))
                if record is None or record.status != AssetCheckExecutionRecordStatus.FAILED:
                    continue
                evaluation = record.evaluation
                if evaluation is not None and evaluation.severity != dg.AssetCheckSeverity.ERROR:
                    continue  # a WARN result does not block downstream steps either
                details = {k: getattr(v, "value", v) for k, v in (evaluation.metadata if evaluation else {}).items()}
                out[demo] = (f"failed blocking check {spec.asset_key.to_user_string()}:{spec.name} "
                             f"(run {record.run_id[:8]}): {details}")
    return out


def _task_frames(store: OutputStore, asset: str, keys, task: str):
    """(demo, trajectory frame, file) of `task`'s demos among the stored partitions of `asset`, one Parquet
    fragment (demo) at a time."""
    dataset = store.dataset(asset, keys)
    if dataset is None:
        return
    for fragment in dataset.get_fragments():
        frame = fragment.to_table(filter=pads.field("task") == task).to_pandas()
        if not frame.empty:
            yield str(frame["demo"].iloc[0]), frame, fragment.path


def _unusable_reason(demo: str, frame: pd.DataFrame, blocked: dict[str, str]) -> str | None:
    """Why a demo cannot be trained on (a failed blocking check, then the trajectory check), or None."""
    if demo in blocked:
        return blocked[demo]
    problems = trajectory_problems(frame)
    return None if trajectory_ok(problems) else f"failed trajectory_jumps: {problems}"


def _task_demos(store: OutputStore, asset: str, keys, task: str, blocked: dict[str, str]) -> list[str]:
    """Demos of `task` among the stored partitions of `asset` that can be trained on."""
    return sorted(demo for demo, frame, _ in _task_frames(store, asset, keys, task)
                  if _unusable_reason(demo, frame, blocked) is None)


def _object_columns(store: OutputStore, demos: dict[str, list[str]]) -> list[str]:
    """obj_<name>_<x|y|z> columns present (with some measured frame) in the object state of *every* usable demo.

    demos: trajectory asset -> demo ids. A demo without object state (no video, perception not
    materialized) leaves the objects out of the whole task, so human and robot chunks share columns.
    """
    common: set[str] | None = None
    for traj_asset, ids in demos.items():
        obj_asset = _OBJECT_ASSETS.get(traj_asset)
        for demo in ids:
            path = store.asset_path(obj_asset, demo, ".parquet") if obj_asset else None
            if path is None or not path.exists():
                return []
            with path.open("rb") as fh:
                state = pq.read_table(fh)
            if state.num_rows == 0:
                return []
            cols = set()
            for name in state.column_names:
                if name.startswith("obj_") and name.endswith("_valid") and any(state.column(name).to_pylist()):
                    base = name[: -len("_valid")]
                    cols |= {f"{base}_{a}" for a in "xyz" if f"{base}_{a}" in state.column_names}
            common = cols if common is None else common & cols
    return sorted(common or [])


def _join_objects(frame: pd.DataFrame, store: OutputStore, traj_asset: str, demo: str,
                  columns: list[str]) -> pd.DataFrame:
    if not columns:
        return frame
    with store.asset_path(_OBJECT_ASSETS[traj_asset], demo, ".parquet").open("rb") as fh:
        state = pq.read_table(fh, columns=["frame", *columns]).to_pandas()
    state["frame"] = state["frame"].astype(frame["frame"].dtype)
    return frame.drop(columns=[c for c in columns if c in frame.columns]).merge(state, on="frame", how="left")


def _chunks_of(store: OutputStore, asset: str, keys, cfg: ChunkConfig, excluded: dict, task: str,
               object_columns: list[str] = (), blocked: dict[str, str] | None = None):
    """Chunks of `task`'s demos among the stored partitions of `asset`, one Parquet fragment (demo) at a time,
    with the demo's object state joined on frame."""
    parts = []
    for demo, frame, path in _task_frames(store, asset, keys, task):
        reason = _unusable_reason(demo, frame, blocked or {})
        if reason is not None:
            excluded[demo] = reason
            continue
        frame = with_rot6d(_join_objects(frame, store, asset, demo, list(object_columns)))
        needed = [*resolve_state_columns(frame.columns, cfg), *resolve_action_columns(cfg),
                  *(Q_COLUMNS if cfg.state_kind == "keypoints" else [])]  # keypoint state: from the axis-angle pose
        run = longest_finite_run(frame, list(dict.fromkeys(needed)))
        if len(run) < cfg.horizon:
            excluded[demo] = f"longest gap-free run is {len(run)} frames (< horizon {cfg.horizon})"
            continue
        parts.append(build_chunks(run, cfg, source=path))
    return parts


from assets_defs.stages import human as _human  # noqa: E402

try:  # per-demo object state (pipeline.perception); without it the chunks have no object columns
    from assets_defs.stages import perception as _perception  # noqa: E402
except ImportError as _exc:
    if "pipeline" not in str(_exc):
        raise
    _OBJECT_ASSETS: dict[str, str] = {}
else:
    _OBJECT_ASSETS = {traj: _perception.OBJECT_STATE_ASSETS[kind]
                      for traj, kind in ((_HUMAN_TRAJ, "human"), (_ROBOT_TRAJ, "robot"))
                      if _perception.OBJECT_STATE_ASSETS[kind] not in _perception.MISSING}

# Every demo partition feeds every task partition; the asset keeps its own task's demos (`task` column).
_FAN_IN_DEPS = [dg.AssetDep(k, partition_mapping=dg.AllPartitionMapping())
                for k in (_HUMAN_TRAJ, "feasibility_replay", _ROBOT_TRAJ, *_OBJECT_ASSETS.values())
                if k not in _human.MISSING]


def _chunk_table(context: dg.AssetExecutionContext, store: OutputStore, cfg: ChunkConfig):
    task = context.partition_key
    human_keys = context.instance.get_dynamic_partitions(human_demos.name)
    robot_keys = context.instance.get_dynamic_partitions(robot_demos.name)
    excluded: dict[str, str] = {}
    blocked = blocked_demos(context.instance, {human_demos.name: human_keys, robot_demos.name: robot_keys})
    with data_errors_as_failures():
        obj_cols = _object_columns(store, {_ROBOT_TRAJ: _task_demos(store, _ROBOT_TRAJ, robot_keys, task, blocked),
                                           _HUMAN_TRAJ: _task_demos(store, _HUMAN_TRAJ, human_keys, task, blocked)})
        parts = _chunks_of(store, _ROBOT_TRAJ, robot_keys, cfg, excluded, task, obj_cols, blocked) + \
            _chunks_of(store, _HUMAN_TRAJ, human_keys, cfg, excluded, task, obj_cols, blocked)
    if not parts:
        raise dg.Failure(description=f"no demo of task {task!r} produced training chunks",
                         metadata={"excluded": dg.MetadataValue.json(excluded)})
    chunks = concat_chunks(parts)
    feas_ds = store.dataset("feasibility_replay", human_keys)
    feasible = {}
    if feas_ds is not None:
        feas = feas_ds.to_table(columns=["demo", "feasible"]).to_pydict()
        feasible = dict(zip(feas["demo"], feas["feasible"]))
    table = chunks_to_table(chunks, feasible, cfg.n_obs_steps)
    human_in = chunks.demos("human")
    metadata = {
        "robot_demos": len(chunks.demos("robot")), "human_demos": len(human_in),
        "robot_chunks": int(chunks.is_robot.sum()), "human_chunks": int((~chunks.is_robot).sum()),
        "state_columns": dg.MetadataValue.json(chunks.state_columns),
        "action_columns": dg.MetadataValue.json(chunks.action_columns), "rotation": cfg.rotation,
        "object_columns": dg.MetadataValue.json(obj_cols),
        "feasible_human_demos": int(sum(feasible.get(d, False) for d in human_in)),
        "excluded_demos": dg.MetadataValue.json(excluded)}
    return table, metadata, feasible


@dg.asset(
    deps=_FAN_IN_DEPS, partitions_def=tasks,
    group_name="training", code_version="chunks-v2", kinds={"pyarrow", "parquet"},
    check_specs=[dg.AssetCheckSpec("feasibility_rate", asset="training_chunks", blocking=False,
                                   description=f"at least {MIN_FEASIBLE_RATE:.0%} of human demos replay feasibly")],
)
def training_chunks(context: dg.AssetExecutionContext, store: OutputStore):
    """(obs, action-chunk) samples, low-dimensional state, from every demo, read lazily partition by partition."""
    table, metadata, feasible = _chunk_table(context, store, CHUNK_CONFIG)
    rate = float(np.mean(list(feasible.values()))) if feasible else 0.0
    yield dg.Output(table, metadata=metadata)
    yield check_result("feasibility_rate", rate >= MIN_FEASIBLE_RATE, blocking_severity=False,
                       feasible_rate=rate, replayed_demos=len(feasible))


def _keypoint_state_error() -> str | None:
    """Why the keypoint-state chunks cannot be built right now (None when they can)."""
    from pipeline.learning.data import keypoint_state
    from pipeline.schema import EE_POS, EE_ROTVEC, GRIPPER

    probe = pd.DataFrame({c: [0.1, 0.2] for c in [*EE_POS, *EE_ROTVEC, GRIPPER]})
    try:
        keypoint_state(probe)
    except Exception as exc:  # reported in the graph's MISSING list instead of failing every training run
        return f"pipeline.learning.data.keypoint_state fails on a plain DataFrame: {type(exc).__name__}: {exc}"
    return None


@dg.asset(
    deps=_FAN_IN_DEPS, partitions_def=tasks,
    group_name="training", code_version="chunks-keypoints-v2", kinds={"pyarrow", "parquet"},
)
def training_chunks_keypoints(context: dg.AssetExecutionContext, store: OutputStore) -> dg.Output:
    """The same samples with the Point-Policy state (end-effector and object points), for policy_pointpolicy."""
    table, metadata, _ = _chunk_table(context, store, ChunkConfig(rotation=CHUNK_CONFIG.rotation, state_kind="keypoints"))
    return dg.Output(table, metadata=metadata)


ASSETS.append(training_chunks)
_KEYPOINT_ERROR = _keypoint_state_error()
if _KEYPOINT_ERROR:
    MISSING["training_chunks_keypoints"] = MISSING["policy_pointpolicy"] = _KEYPOINT_ERROR
else:
    ASSETS.append(training_chunks_keypoints)


def _read_chunks(context, store: OutputStore, asset: str = "training_chunks"):
    with store.asset_path(asset, context.partition_key, ".parquet").open("rb") as fh:
        table = pq.read_table(fh)
    return table, table_to_chunks(table)


def _curve_figure(x, ys: dict, xlabel: str, ylabel: str, hline=None):
    fig, ax = plt.subplots(figsize=(4, 2.5))
    for label, y in ys.items():
        ax.plot(x, y, lw=1, label=label)
    if hline is not None:
        ax.axhline(hline, color="r", ls="--", lw=1)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if len(ys) > 1:
        ax.legend(fontsize=7)
    return fig


def _decision_accuracy(result: ClassifierResult) -> np.ndarray | None:
    acc = result.val_accuracy
    if not acc:
        return None
    return np.asarray(acc.get("balanced_prior_removed", acc["balanced"]))


@dg.asset(
    deps=["training_chunks"], partitions_def=tasks, group_name="training", code_version="classifier-v1",
    io_manager_key="checkpoint_io_manager", kinds={"pytorch"},
    check_specs=[dg.AssetCheckSpec("classifier_heldout_accuracy", asset="embodiment_classifier", blocking=True,
                                   description="held-out balanced accuracy over the low-noise quarter of k")],
)
def embodiment_classifier(context: dg.AssetExecutionContext, store: OutputStore, training: TrainingSettings):
    """Embodiment classifier c(k, A^k, s), trained with whole demos held out."""
    _, chunks = _read_chunks(context, store)
    torch.set_num_threads(training.torch_threads)
    cfg = ClassifierConfig(num_steps=training.classifier_steps, batch_size=training.batch_size,
                           seed=training.seed, progress=False, hidden_dims=list(training.classifier_hidden_dims))
    diffusion = DiffusionConfig()
    with data_errors_as_failures():
        result = train_classifier(chunks, cfg, diffusion)
    accuracy = _decision_accuracy(result)
    low_k = float(accuracy[: max(1, len(accuracy) // 4)].mean()) if accuracy is not None else float("nan")
    ckpt = Checkpoint(
        state_dict=result.model.state_dict(), normalizer=result.normalizer.state_dict(),
        config={"classifier": to_dict(cfg), "diffusion": to_dict(diffusion), "horizon": chunks.horizon,
                "action_dim": chunks.action_dim, "obs_shape": list(chunks.obs_shape),
                "n_obs_steps": int(chunks.obs.shape[1]), "train_demos": result.train_demos,
                "val_demos": result.val_demos, "state_columns": list(chunks.state_columns),
                "action_columns": list(chunks.action_columns)},
        metrics={"heldout_low_k_accuracy": low_k, "final_loss": float(np.mean(result.losses[-50:])),
                 "accuracy_by_k": None if accuracy is None else accuracy.tolist()})
    plots = plot_metadata(_curve_figure(np.arange(len(result.losses)), {"loss": result.losses}, "step", "BCE"),
                          f"embodiment_classifier/{context.partition_key}_loss", store)
    if accuracy is not None:
        plots.update(plot_metadata(_curve_figure(np.arange(len(accuracy)), {"held-out": accuracy}, "k",
                                                 "balanced accuracy", hline=0.5),
                                   f"embodiment_classifier/{context.partition_key}_accuracy_vs_k", store))
    yield dg.Output(ckpt, metadata={"val_demos": len(result.val_demos), **plots})
    yield check_result("classifier_heldout_accuracy", low_k >= training.min_classifier_accuracy,
                       heldout_low_k_accuracy=low_k, threshold=training.min_classifier_accuracy)


ASSETS.append(embodiment_classifier)


def classifier_from_checkpoint(ckpt: Checkpoint) -> ClassifierResult:
    cfg = from_dict(ClassifierConfig, ckpt.config["classifier"])
    diffusion = from_dict(DiffusionConfig, ckpt.config["diffusion"])
    model = EmbodimentClassifier(ckpt.config["horizon"], ckpt.config["action_dim"], tuple(ckpt.config["obs_shape"]),
                                 ckpt.config["n_obs_steps"], cfg, diffusion.num_train_timesteps)
    model.load_state_dict(ckpt.state_dict)
    model.eval().requires_grad_(False)
    return ClassifierResult(model, ChunkNormalizer.from_state_dict(unflatten(ckpt.normalizer)), cfg, diffusion,
                            ckpt.config["train_demos"], ckpt.config["val_demos"])


@dg.asset(
    deps=["training_chunks"], partitions_def=tasks, group_name="training", code_version="kstar-v1", kinds={"pytorch", "parquet"},
    check_specs=[dg.AssetCheckSpec("kstar_distribution", asset="kstar_annotations", blocking=True,
                                   description="some human chunks are usable at some k (k* < K)")],
)
def kstar_annotations(context: dg.AssetExecutionContext, embodiment_classifier: Checkpoint, store: OutputStore,
                      training: TrainingSettings):
    """k* per human chunk (the lowest noise level where it passes as robot), with the per-k curves."""
    _, chunks = _read_chunks(context, store)
    result = classifier_from_checkpoint(embodiment_classifier)
    torch.set_num_threads(training.torch_threads)
    with data_errors_as_failures():
        ks = annotate_kstar(result, chunks, KStarConfig(num_draws=training.kstar_draws, seed=training.seed))
    K = ks.num_train_timesteps
    frame = ks.to_frame()
    fig, ax = plt.subplots(figsize=(4, 2.5))
    ax.hist(ks.kstar, bins=np.arange(0, K + 2) - 0.5)
    ax.set_xlabel("k*")
    ax.set_ylabel("human chunks")
    never = float(np.mean(ks.kstar >= K)) if len(ks.kstar) else 1.0
    yield dg.Output(frame, metadata={
        "kstar_mean": float(np.mean(ks.kstar)) if len(ks.kstar) else float("nan"),
        "kstar_median": float(np.median(ks.kstar)) if len(ks.kstar) else float("nan"),
        "never_usable_fraction": never,
        "usable_fraction": dg.MetadataValue.json([round(float(v), 4) for v in ks.usable_fraction]),
        **plot_metadata(fig, f"kstar_annotations/{context.partition_key}_histogram", store),
        **plot_metadata(_curve_figure(np.arange(K), {"usable": ks.usable_fraction}, "k", "usable fraction"),
                        f"kstar_annotations/{context.partition_key}_usable_fraction", store)})
    yield check_result("kstar_distribution", len(ks.kstar) > 0 and never < 1.0 and np.isfinite(ks.curves).all(),
                       human_chunks=len(ks.kstar), never_usable_fraction=never)


ASSETS.append(kstar_annotations)


def _train_config(training: TrainingSettings, method: str, **overrides) -> TrainConfig:
    """The policy TrainConfig from the training resource: the fan-in's chunking (CHUNK_CONFIG), optimizer
    learning rate and warm-up from the settings."""
    cfg = dict(method=method, num_steps=training.policy_steps, batch_size=training.batch_size, seed=training.seed,
               progress=False, num_threads=training.torch_threads, chunk=CHUNK_CONFIG,
               unet=UNetConfig(down_dims=list(training.unet_down_dims)),
               optim=OptimConfig(lr=training.policy_lr, warmup_steps=training.policy_warmup_steps),
               kstar_sampling=training.kstar_sampling)
    return TrainConfig(**{**cfg, **overrides})


def _check_columns(chunks, cfg: TrainConfig, asset: str) -> None:
    """The stored chunks must act in the columns the training config names (a stale table, e.g. axis-angle
    actions from before the 6D default, is refused rather than trained on)."""
    want = resolve_action_columns(cfg.chunk)
    if list(chunks.action_columns) != want:
        raise dg.Failure(description=f"{asset} has action columns {list(chunks.action_columns)}, the training "
                                     f"config expects {want} (rotation={cfg.chunk.rotation!r}); re-materialize "
                                     f"{asset} [field=action_columns]")


def _policy_output(context, store: OutputStore, method: str, cfg: TrainConfig, chunks, result,
                   extra_config: dict | None = None, extra_metadata: dict | None = None) -> dg.Output:
    state = {f"{stage}.{k}": v for stage, net in result.policy.nets.items() for k, v in net.state_dict().items()}
    final = {stage: float(np.mean(v[-50:])) for stage, v in result.losses.items()}
    ckpt = Checkpoint(
        state_dict=state, normalizer=result.policy.normalizer.state_dict(),
        config={"train": to_dict(cfg), "obs_shape": list(chunks.obs_shape), "action_dim": chunks.action_dim,
                "stages": list(result.policy.nets), "state_columns": list(chunks.state_columns),
                "action_columns": list(chunks.action_columns), "rotation": cfg.chunk.rotation,
                "trained": True, **(extra_config or {})},
        metrics={"final_loss": float(np.mean(list(final.values()))), "counted_fraction": result.counted_fraction,
                 **{f"final_loss_{k}": v for k, v in final.items()}})
    fig = _curve_figure(np.arange(len(next(iter(result.losses.values())))), result.losses, "step", "loss")
    context.log.info(f"policy_{method}: final loss {final}")
    plots = plot_metadata(fig, f"policy_{method}/{context.partition_key}_loss", store)
    return dg.Output(ckpt, metadata={"chunks": len(chunks), "trained": True,
                                     "action_columns": dg.MetadataValue.json(list(chunks.action_columns)),
                                     "lr": cfg.optim.lr, "warmup_steps": cfg.optim.warmup_steps,
                                     **(extra_metadata or {}), **plots})


def _train_policy(context, store: OutputStore, training: TrainingSettings, method: str,
                  kstar_table: pd.DataFrame | None) -> dg.Output:
    table, chunks = _read_chunks(context, store, _chunk_asset(method))
    cfg = _train_config(training, method)
    _check_columns(chunks, cfg, _chunk_asset(method))
    kwargs = {}
    if kstar_table is not None:  # robot chunks always count (k* = 0)
        k_by_chunk = {(d, int(f)): int(k) for d, f, k in
                      zip(kstar_table["demo"], kstar_table["frame"], kstar_table["kstar"])}
        missing = [(d, int(f)) for d, f, r in zip(chunks.demo, chunks.frame, chunks.is_robot.numpy())
                   if not r and (d, int(f)) not in k_by_chunk]
        if missing:
            raise dg.Failure(description=f"kstar_annotations has no k* for chunk {missing[0]} "
                                         f"[field=kstar]")
        kwargs["kstar"] = np.array([0 if r else k_by_chunk[(d, int(f))] for d, f, r in
                                    zip(chunks.demo, chunks.frame, chunks.is_robot.numpy())], dtype=np.int64)
    if method == "filtered":
        kwargs["feasible_demos"] = feasible_demos(table)
    with data_errors_as_failures():
        result = train_policy(chunks, cfg, **kwargs)
    return _policy_output(context, store, method, cfg, chunks, result)


def _chunk_asset(method: str) -> str:
    return "training_chunks_keypoints" if method == "pointpolicy" else "training_chunks"


def _policy_asset(method: str):
    version = "v3" if method == "xdiffusion" else "v2"  # v3: batches of valid (chunk, k) pairs
    spec = dict(name=f"policy_{method}", deps=[_chunk_asset(method)], partitions_def=tasks, group_name="training",
                code_version=f"policy-{method}-{version}", io_manager_key="checkpoint_io_manager", kinds={"pytorch"},
                description=f"Diffusion Policy trained with the {method!r} recipe.")
    if method == "xdiffusion":
        @dg.asset(**spec)
        def policy(context: dg.AssetExecutionContext, kstar_annotations: pd.DataFrame, store: OutputStore,
                   training: TrainingSettings) -> dg.Output:
            return _train_policy(context, store, training, method, kstar_annotations)
    else:
        @dg.asset(**spec)
        def policy(context: dg.AssetExecutionContext, store: OutputStore, training: TrainingSettings) -> dg.Output:
            return _train_policy(context, store, training, method, None)
    return policy


for _method in LOWDIM_METHODS:
    if f"policy_{_method}" not in MISSING:
        ASSETS.append(_policy_asset(_method))


# --- motiontracks: image state (the stored masked images), naive co-training ---------------------------------

try:  # the masked-image CNN is registered with the learning core by pipeline.perception
    from pipeline.eval.encoders import image_encoder_name
    from pipeline.perception.image_chunks import image_chunks_like, stack_cameras
    IMAGE_ENCODER = image_encoder_name()
except (ImportError, RuntimeError) as _exc:
    MISSING["policy_motiontracks"] = f"needs the perception stage's image encoder: {_exc}"
    IMAGE_ENCODER = None


def stored_images(store: OutputStore, chunks, size: int) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """{demo: (T, 3 * cameras, size, size) uint8} from the masked images the per-demo perception assets stored
    (observations/<object_state | robot_object_state>/<demo>.parquet), for the demos of `chunks`; and
    demo -> why it has none (no video: the object-state asset stored no observations)."""
    images, missing = {}, {}
    robot = set(chunks.demos("robot"))
    for demo in chunks.demos():
        traj = _ROBOT_TRAJ if demo in robot else _HUMAN_TRAJ
        obj_asset = _OBJECT_ASSETS.get(traj)
        path = store.asset_path(f"observations/{obj_asset}", demo, ".parquet") if obj_asset else None
        if path is None or not path.exists():
            missing[demo] = f"no stored masked images ({obj_asset or 'object state'} has no observations: no video)"
            continue
        with path.open("rb") as fh:
            table = pq.read_table(fh, columns=["demo", "camera", "frame", "png"]).to_pandas()
        if table.empty:
            missing[demo] = "stored observations are empty"
            continue
        images[demo] = stack_cameras(table, size)
    return images, missing


def _untrained(context, cfg: TrainConfig, reason: str, missing: dict[str, str]):
    """No demo pair with images (e.g. keypoint-only data): an empty checkpoint saying why, and a WARN check."""
    context.log.warning(f"policy_motiontracks[{context.partition_key}] not trained: {reason}")
    ckpt = Checkpoint(state_dict={}, config={"train": to_dict(cfg), "trained": False, "reason": reason})
    yield dg.Output(ckpt, metadata={"trained": False, "reason": reason,
                                    "demos_without_images": dg.MetadataValue.json(missing)})
    yield check_result("image_observations", False, blocking_severity=False, reason=reason,
                       demos_without_images=len(missing))


if "policy_motiontracks" not in MISSING:
    @dg.asset(
        name="policy_motiontracks", deps=["training_chunks"], partitions_def=tasks, group_name="training",
        code_version="policy-motiontracks-v1", io_manager_key="checkpoint_io_manager", kinds={"pytorch"},
        check_specs=[dg.AssetCheckSpec("image_observations", asset="policy_motiontracks", blocking=False,
                                       description="the task has robot and human demos with stored masked images")],
    )
    def policy_motiontracks(context: dg.AssetExecutionContext, store: OutputStore, training: TrainingSettings):
        """Motion Tracks-style baseline: Diffusion Policy with the masked-image state (every camera stacked),
        naive co-training on robot and human chunks, the registered image encoder. The chunks are
        training_chunks' rows (same demos, frames and actions), their state swapped for the stored images."""
        _, lowdim = _read_chunks(context, store)
        encoder = EncoderConfig(name=IMAGE_ENCODER, output_dim=64,
                                kwargs={"widths": list(training.image_encoder_widths)})
        cfg = _train_config(training, "motiontracks", num_steps=training.image_policy_steps,
                            batch_size=training.image_batch_size, encoder=encoder)
        _check_columns(lowdim, cfg, "training_chunks")
        with data_errors_as_failures():
            images, missing = stored_images(store, lowdim, training.image_size)
        usable = lowdim.select_demos(images)
        if len(usable.robot()) == 0 or len(usable.human()) == 0:
            yield from _untrained(context, cfg, "no robot and human demos with stored masked images "
                                                f"({len(images)} demo(s) with images)", missing)
            return
        torch.set_num_threads(training.torch_threads)
        with data_errors_as_failures():
            chunks = image_chunks_like(usable, images)
            result = train_policy(chunks, cfg)
        yield _policy_output(context, store, "motiontracks", cfg, chunks, result,
                             extra_config={"image_size": int(training.image_size)},
                             extra_metadata={"image_shape": dg.MetadataValue.json(list(chunks.obs_shape)),
                                             "demos_without_images": dg.MetadataValue.json(missing)})
        yield check_result("image_observations", not missing, blocking_severity=False,
                           image_demos=len(images), demos_without_images=len(missing))

    ASSETS.append(policy_motiontracks)


def policy_trained(ckpt: Checkpoint) -> bool:
    return bool(ckpt.config.get("trained", True))


def policy_from_checkpoint(ckpt: Checkpoint):
    """Inference DiffusionPolicy from a policy_<method> checkpoint (EMA weights)."""
    from pipeline.learning.policy import DenoiserNet, DiffusionPolicy

    if not policy_trained(ckpt):
        raise ValueError(f"this policy checkpoint was not trained: {ckpt.config.get('reason')}")
    cfg = from_dict(TrainConfig, ckpt.config["train"])
    obs_shape = tuple(ckpt.config["obs_shape"])
    nets = {}
    for stage in ckpt.config["stages"]:
        prefix = f"{stage}."
        net = DenoiserNet(obs_shape, int(ckpt.config["action_dim"]), cfg)
        net.load_state_dict({k[len(prefix):]: v for k, v in ckpt.state_dict.items() if k.startswith(prefix)})
        nets[stage] = net
    return DiffusionPolicy(nets, ChunkNormalizer.from_state_dict(unflatten(ckpt.normalizer)), cfg, obs_shape,
                           state_columns=ckpt.config["state_columns"], action_columns=ckpt.config["action_columns"])
