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
from pipeline.learning.config import (ChunkConfig, ClassifierConfig, DiffusionConfig, KStarConfig, TrainConfig, UNetConfig,
                                      from_dict, to_dict)
from pipeline.learning.data import build_chunks, concat_chunks, resolve_state_columns
from pipeline.learning.kstar import annotate_kstar
from pipeline.learning.normalizer import ChunkNormalizer
from pipeline.learning.training import train_policy
from pipeline.schema import Q_COLUMNS

MISSING: dict[str, str] = {}
ASSETS: list = []
MIN_FEASIBLE_RATE = 0.1
# The policy methods that train from the low-dimensional chunk table.
POLICY_METHODS = ("robot_only", "naive", "filtered", "xdiffusion", "demodiffusion", "pointpolicy")
MISSING["policy_motiontracks"] = "needs image observations and an image encoder (segmentation issue)"

_HUMAN_TRAJ = "retargeted_trajectory"
_ROBOT_TRAJ = "robot_trajectory"


def _task_demos(store: OutputStore, asset: str, keys, task: str) -> list[str]:
    """Demos of `task` among the stored partitions of `asset` that pass the trajectory check (the ones
    that can be trained on), one fragment at a time."""
    dataset = store.dataset(asset, keys)
    if dataset is None:
        return []
    demos = []
    for fragment in dataset.get_fragments():
        frame = fragment.to_table(filter=pads.field("task") == task).to_pandas()
        if not frame.empty and trajectory_ok(trajectory_problems(frame)):
            demos.append(str(frame["demo"].iloc[0]))
    return sorted(demos)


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
               object_columns: list[str] = ()):
    """Chunks of `task`'s demos among the stored partitions of `asset`, one Parquet fragment (demo) at a time,
    with the demo's object state joined on frame."""
    dataset = store.dataset(asset, keys)
    if dataset is None:
        return []
    parts = []
    for fragment in dataset.get_fragments():
        frame = fragment.to_table(filter=pads.field("task") == task).to_pandas()
        if frame.empty:
            continue
        demo = str(frame["demo"].iloc[0])
        problems = trajectory_problems(frame)
        if not trajectory_ok(problems):
            excluded[demo] = f"failed trajectory_jumps: {problems}"
            continue
        frame = _join_objects(frame, store, asset, demo, list(object_columns))
        run = longest_finite_run(frame, resolve_state_columns(frame.columns, cfg) + list(Q_COLUMNS))
        if len(run) < cfg.horizon:
            excluded[demo] = f"longest gap-free run is {len(run)} frames (< horizon {cfg.horizon})"
            continue
        parts.append(build_chunks(run, cfg, source=fragment.path))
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
    with data_errors_as_failures():
        obj_cols = _object_columns(store, {_ROBOT_TRAJ: _task_demos(store, _ROBOT_TRAJ, robot_keys, task),
                                           _HUMAN_TRAJ: _task_demos(store, _HUMAN_TRAJ, human_keys, task)})
        parts = _chunks_of(store, _ROBOT_TRAJ, robot_keys, cfg, excluded, task, obj_cols) + \
            _chunks_of(store, _HUMAN_TRAJ, human_keys, cfg, excluded, task, obj_cols)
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
        "object_columns": dg.MetadataValue.json(obj_cols),
        "feasible_human_demos": int(sum(feasible.get(d, False) for d in human_in)),
        "excluded_demos": dg.MetadataValue.json(excluded)}
    return table, metadata, feasible


@dg.asset(
    deps=_FAN_IN_DEPS, partitions_def=tasks,
    group_name="training", code_version="chunks-v1", kinds={"pyarrow", "parquet"},
    check_specs=[dg.AssetCheckSpec("feasibility_rate", asset="training_chunks", blocking=False,
                                   description=f"at least {MIN_FEASIBLE_RATE:.0%} of human demos replay feasibly")],
)
def training_chunks(context: dg.AssetExecutionContext, store: OutputStore):
    """(obs, action-chunk) samples, low-dimensional state, from every demo, read lazily partition by partition."""
    table, metadata, feasible = _chunk_table(context, store, ChunkConfig())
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
    group_name="training", code_version="chunks-keypoints-v1", kinds={"pyarrow", "parquet"},
)
def training_chunks_keypoints(context: dg.AssetExecutionContext, store: OutputStore) -> dg.Output:
    """The same samples with the Point-Policy state (end-effector and object points), for policy_pointpolicy."""
    table, metadata, _ = _chunk_table(context, store, ChunkConfig(state_kind="keypoints"))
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
                "val_demos": result.val_demos},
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


def _train_policy(context, store: OutputStore, training: TrainingSettings, method: str,
                  kstar_table: pd.DataFrame | None) -> dg.Output:
    table, chunks = _read_chunks(context, store, _chunk_asset(method))
    cfg = TrainConfig(method=method, num_steps=training.policy_steps, batch_size=training.batch_size,
                      seed=training.seed, progress=False, num_threads=training.torch_threads,
                      unet=UNetConfig(down_dims=list(training.unet_down_dims)))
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
    state = {f"{stage}.{k}": v for stage, net in result.policy.nets.items() for k, v in net.state_dict().items()}
    final = {stage: float(np.mean(v[-50:])) for stage, v in result.losses.items()}
    ckpt = Checkpoint(
        state_dict=state, normalizer=result.policy.normalizer.state_dict(),
        config={"train": to_dict(cfg), "obs_shape": list(chunks.obs_shape), "action_dim": chunks.action_dim,
                "stages": list(result.policy.nets), "state_columns": list(chunks.state_columns),
                "action_columns": list(chunks.action_columns)},
        metrics={"final_loss": float(np.mean(list(final.values()))), "counted_fraction": result.counted_fraction,
                 **{f"final_loss_{k}": v for k, v in final.items()}})
    fig = _curve_figure(np.arange(len(next(iter(result.losses.values())))), result.losses, "step", "loss")
    context.log.info(f"policy_{method}: final loss {final}")
    plots = plot_metadata(fig, f"policy_{method}/{context.partition_key}_loss", store)
    return dg.Output(ckpt, metadata={"chunks": len(chunks), **plots})


def _chunk_asset(method: str) -> str:
    return "training_chunks_keypoints" if method == "pointpolicy" else "training_chunks"


def _policy_asset(method: str):
    spec = dict(name=f"policy_{method}", deps=[_chunk_asset(method)], partitions_def=tasks, group_name="training",
                code_version=f"policy-{method}-v1", io_manager_key="checkpoint_io_manager", kinds={"pytorch"},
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


for _method in POLICY_METHODS:
    if f"policy_{_method}" not in MISSING:
        ASSETS.append(_policy_asset(_method))


def policy_from_checkpoint(ckpt: Checkpoint):
    """Inference DiffusionPolicy from a policy_<method> checkpoint (EMA weights)."""
    from pipeline.learning.policy import DenoiserNet, DiffusionPolicy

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
