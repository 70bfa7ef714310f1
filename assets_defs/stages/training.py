"""Fan-in assets, one partition per task: task_demos (the task's demo manifest) -> training_chunks (+ the
keypoint-state table) -> kstar_classifier -> kstar_annotations -> policy_<method>, one asset per row of the
method table (pipeline.learning.methods). A policy asset logs its training step about once a second
(assets_defs.progress), which the run's log shows and the main job prints as progress."""

import dataclasses

import dagster as dg
import numpy as np
import pandas as pd
import torch

from assets_defs.partitions import human_demos, robot_demos
from assets_defs.progress import step_reporter
from assets_defs.resources import RawData, Settings, Store
from assets_defs.stages.common import check_result, check_spec, data_errors_as_failures, figure_metadata, stage_asset
from pipeline import figures
from pipeline.learning.classifier import ClassifierResult, train_classifier
from pipeline.learning.data import ChunkSet, feasible_demos_of
from pipeline.learning.dataset import manifest_version, task_chunks_from_store, task_manifest
from pipeline.learning.kstar import annotate_kstar
from pipeline.learning.methods import METHOD_TABLE
from pipeline.learning.policy import UntrainedPolicy
from pipeline.learning.store_training import train_from_store
from pipeline.quality import Check
from pipeline.stages import stage

# Every demo partition feeds every task's manifest (its declared per-demo inputs, read with every partition:
# common.partition_mapping); the manifest's data version changes only with the task's own demos, and the rest of
# the fan-in hangs off it, one task partition to one.
@stage_asset("task_demos", kinds={"pandas", "parquet"})
def task_demos(context: dg.AssetExecutionContext, raw: RawData, store: Store) -> dg.Output:
    """The task's demos: current verdict (registration now included), reason and a digest of each one's stored
    outputs. Its data version is that content's hash, so a new, changed or refused demo marks only its own task's
    fan-in unsynced."""
    manifest = task_manifest(store.get(), context.partition_key,
                             context.instance.get_dynamic_partitions(human_demos.name),
                             context.instance.get_dynamic_partitions(robot_demos.name), raw.path())
    version = manifest_version(manifest, context.assets_def.code_versions_by_key[context.asset_key] or "")
    counts = manifest.groupby("embodiment")["usable"].agg(["size", "sum"])
    metadata = {f"{e}_demos": int(counts.loc[e, "size"]) if e in counts.index else 0 for e in ("robot", "human")}
    metadata.update({f"usable_{e}_demos": int(counts.loc[e, "sum"]) if e in counts.index else 0
                     for e in ("robot", "human")})
    metadata["refused"] = dg.MetadataValue.md(
        "\n".join(f"- `{r.demo}`: {r.reason}" for r in manifest.itertuples() if not r.usable) or "none")
    return dg.Output(manifest, data_version=dg.DataVersion(version), metadata=metadata)


def _threads(settings: Settings) -> None:
    torch.set_num_threads(settings.config().torch_threads or torch.get_num_threads())


def _chunk_table(context: dg.AssetExecutionContext, raw: RawData, store: Store, settings: Settings, state_kind: str):
    cfg = settings.config()
    with data_errors_as_failures():
        task = task_chunks_from_store(store.get(), raw.path(), context.partition_key,
                                      context.instance.get_dynamic_partitions(human_demos.name),
                                      context.instance.get_dynamic_partitions(robot_demos.name),
                                      dataclasses.replace(cfg.chunk, state_kind=state_kind))
    if task.chunks is None:
        raise dg.Failure(description=f"no demo of task {task.task!r} produced training chunks",
                         metadata={"excluded_demos": dg.MetadataValue.json(task.excluded)})
    c = task.chunks
    metadata = {"robot_demos": len(c.demos("robot")), "human_demos": len(c.demos("human")),
                "robot_chunks": int(c.is_robot.sum()), "human_chunks": int((~c.is_robot).sum()),
                "state_columns": dg.MetadataValue.json(c.state_columns),
                "object_columns": dg.MetadataValue.json(task.object_columns),
                "feasible_human_demos": int(sum(task.feasible.get(d, False) for d in c.demos("human"))),
                "excluded_demos": dg.MetadataValue.json(task.excluded)}
    return task, dg.Output(task.to_arrow(), metadata=metadata)


@stage_asset("training_chunks", kinds={"pyarrow", "parquet"},
             check_specs=[check_spec("training_chunks", "feasibility_rate", "enough human demos replay feasibly")])
def training_chunks(context: dg.AssetExecutionContext, raw: RawData, store: Store, settings: Settings):
    """(obs, action-chunk) samples, low-dimensional state, from every usable demo of the task."""
    task, output = _chunk_table(context, raw, store, settings, "lowdim")
    rate = float(np.mean(list(task.feasible.values()))) if task.feasible else 0.0
    limit = settings.config().quality.min_feasible_rate
    yield output
    yield check_result(Check("feasibility_rate", "training_chunks", rate >= limit,
                             f"{rate:.0%} of {len(task.feasible)} replayed human demos are feasible (limit {limit:.0%})",
                             "warn", {"feasible_rate": rate, "replayed_demos": len(task.feasible)}))


@stage_asset("keypoint_chunks", kinds={"pyarrow", "parquet"})
def keypoint_chunks(context: dg.AssetExecutionContext, raw: RawData, store: Store,
                    settings: Settings) -> dg.Output:
    """The same samples with the keypoint state (end-effector and object points)."""
    return _chunk_table(context, raw, store, settings, "keypoints")[1]


def _chunks(store: Store, asset: str, task: str) -> tuple[ChunkSet, dict[str, bool]]:
    table = store.get().read_table(asset, task)
    return ChunkSet.from_arrow(table), {d: True for d in feasible_demos_of(table)}


@stage_asset("kstar_classifier", io_manager_key="model_io_manager", kinds={"pytorch"},
             check_specs=[check_spec("kstar_classifier", "classifier_heldout_accuracy",
                                     "held-out balanced accuracy over the low-noise quarter of k", blocking=True)])
def kstar_classifier(context: dg.AssetExecutionContext, store: Store, settings: Settings):
    """Embodiment classifier c(k, A^k, s), trained with whole demos (or time blocks of a task's only demo) held out;
    cross-fitted and calibrated as ClassifierConfig says (docs/learning.md, "Cross-fitted, calibrated k*")."""
    cfg, (chunks, _) = settings.config(), _chunks(store, "training_chunks", context.partition_key)
    _threads(settings)
    with data_errors_as_failures():
        result = train_classifier(chunks, cfg.classifier, cfg.policy.diffusion, task=context.partition_key)
    acc = result.val_accuracy or {}
    curve = np.asarray(acc.get("balanced_prior_removed", acc.get("balanced", [np.nan])))
    low_k = float(curve[: max(1, len(curve) // 4)].mean())
    result.metrics = {"heldout_low_k_accuracy": low_k, "final_loss": float(np.mean(result.losses[-50:]))}
    plots = figure_metadata(figures.curves(np.arange(len(result.losses)), {"loss": result.losses}, "training step",
                                           "binary cross-entropy (nats)", title="Embodiment classifier training loss"),
                            f"kstar_classifier/{context.partition_key}_loss", store.get())
    if acc:
        plots.update(figure_metadata(figures.curves(np.arange(len(curve)), {"held-out demos": curve}, "diffusion step k",
                                                    "balanced accuracy (fraction)", hline=0.5, hline_label="chance",
                                                    title="Classifier accuracy on held-out demos per noise level"),
                                     f"kstar_classifier/{context.partition_key}_accuracy_vs_k", store.get()))
    if result.reliability:
        plots.update(figure_metadata(figures.reliability_curve(result.reliability),
                                     f"kstar_classifier/{context.partition_key}_reliability", store.get()))
    heldout = {k: v if isinstance(v, (int, float, str, bool)) else dg.MetadataValue.json(v)
               for k, v in result.heldout_summary().items() if v is not None}
    if result.heldout_robot_kstar is not None:
        values, counts = np.unique(result.heldout_robot_kstar, return_counts=True)
        heldout["heldout_robot_kstar_counts"] = dg.MetadataValue.json({str(int(v)): int(c)
                                                                       for v, c in zip(values, counts)})
    yield dg.Output(result, metadata={"val_demos": len(result.val_demos), **result.metrics, **heldout,
                                      "fold_splits": dg.MetadataValue.json(result.folds), **plots})
    limit = cfg.quality.min_classifier_accuracy
    yield check_result(Check("classifier_heldout_accuracy", "kstar_classifier", low_k >= limit,
                             f"held-out balanced accuracy {low_k:.2f} over the low-noise quarter of k (limit {limit})",
                             figures={"heldout_low_k_accuracy": low_k, "threshold": limit}))


@stage_asset("kstar_annotations", kinds={"pytorch", "parquet"},
             check_specs=[check_spec("kstar_annotations", "kstar_distribution", "some human chunks are usable at some k",
                                     blocking=True)])
def kstar_annotations(context: dg.AssetExecutionContext, kstar_classifier: ClassifierResult, store: Store,
                      settings: Settings):
    """k* per human chunk (the lowest noise level where it passes as robot), with the per-k curves."""
    chunks, _ = _chunks(store, "training_chunks", context.partition_key)
    _threads(settings)
    with data_errors_as_failures():
        ks = annotate_kstar(kstar_classifier, chunks, settings.config().kstar)
    K, never = ks.num_train_timesteps, float(np.mean(ks.kstar >= ks.num_train_timesteps)) if len(ks.kstar) else 1.0
    usable = {"usable (folds' mean curve)" if ks.fold_usable_fraction is not None else "usable": ks.usable_fraction}
    spread = {}
    if ks.fold_usable_fraction is not None:  # cross-fitted: each fold's own k*, to show how far the folds agree
        usable.update({f"fold {i + 1}": f for i, f in enumerate(ks.fold_usable_fraction)})
        spread = {"kstar_fold_std_median": float(np.median(ks.fold_kstar_std)),
                  "kstar_fold_std_p90": float(np.percentile(ks.fold_kstar_std, 90))}
    yield dg.Output(ks.to_frame(), metadata={
        "kstar_median": float(np.median(ks.kstar)) if len(ks.kstar) else float("nan"), "never_usable_fraction": never,
        **spread,
        **figure_metadata(figures.kstar_histogram(ks.kstar, K), f"kstar_annotations/{context.partition_key}_histogram",
                          store.get()),
        **figure_metadata(figures.curves(np.arange(K), usable, "diffusion step k",
                                         "fraction of human chunks usable (k >= k*)",
                                         title="Human chunks X-Diffusion trains on, per noise level"),
                          f"kstar_annotations/{context.partition_key}_usable_fraction", store.get())})
    yield check_result(Check("kstar_distribution", "kstar_annotations",
                             len(ks.kstar) > 0 and never < 1.0 and bool(np.isfinite(ks.curves).all()),
                             f"{never:.0%} of {len(ks.kstar)} human chunks are never usable",
                             figures={"human_chunks": len(ks.kstar), "never_usable_fraction": never}))


def _train(context, store: Store, settings: Settings, method: str, kstar_frame: pd.DataFrame | None):
    spec, cfg = METHOD_TABLE[method], settings.config()
    _threads(settings)
    with data_errors_as_failures():
        trained = train_from_store(store.get(), cfg, method, context.partition_key, kstar=kstar_frame,
                                   nproc=cfg.train_nproc,
                                   progress=step_reporter(context.log.info, spec.asset, context.partition_key))
    metadata = {}
    if spec.state_kind == "image":
        metadata["demos_without_images"] = dg.MetadataValue.json(trained.demos_without_images)
    if trained.result is None:
        return dg.Output(UntrainedPolicy(method, trained.reason),
                         metadata={"trained": False, "reason": trained.reason, **metadata})
    result = trained.result
    final = {stage: float(np.mean(v[-50:])) for stage, v in result.losses.items()}
    result.policy.metrics = {"final_loss": float(np.mean(list(final.values()))), **result.counted_fraction}
    steps = np.arange(len(next(iter(result.losses.values()))))
    return dg.Output(result.policy, metadata={
        "chunks": len(trained.chunks), "trained": True, **result.policy.metrics, **metadata,
        **figure_metadata(figures.curves(steps, result.losses, "training step", "loss (MSE of the denoiser's prediction)",
                                         title=f"Policy training loss, {method}"),
                          f"{METHOD_TABLE[method].asset}/{context.partition_key}_loss", store.get())})


def _policy_asset(method: str):
    spec = METHOD_TABLE[method]
    build = stage_asset(spec.asset, io_manager_key="model_io_manager", kinds={"pytorch"},
                        description=f"Diffusion Policy, {method}: {stage(spec.asset).description}.")
    if spec.needs_kstar:
        @build
        def policy(context: dg.AssetExecutionContext, kstar_annotations: pd.DataFrame, store: Store,
                   settings: Settings) -> dg.Output:
            return _train(context, store, settings, method, kstar_annotations)
    else:
        @build
        def policy(context: dg.AssetExecutionContext, store: Store, settings: Settings) -> dg.Output:
            return _train(context, store, settings, method, None)
    return policy


POLICY_ASSETS = [_policy_asset(m) for m in METHOD_TABLE]
