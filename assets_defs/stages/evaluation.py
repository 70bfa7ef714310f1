"""Per task: evaluation (closed-loop simulator rollouts of every policy_<method>); over all tasks: report.

Thin calls into pipeline.eval (docs/evaluation.md): `evaluate_policy` per policy checkpoint with the
task's calibrated rig, and `write_report` over the collected results. Rollouts are slow (MuJoCo
physics, two rendered cameras, perception per re-planning step), so these assets are in their own
`evaluation_job` and not in `materialize_all`'s phases; materialize them from the UI or with
`dg.materialize` when the policies are trained.
"""

import base64
from pathlib import Path

import dagster as dg
import torch

from assets_defs.checkpoints import load_checkpoint
from assets_defs.raw import robot_demos, human_demos, tasks
from assets_defs.settings import EvaluationSettings
from assets_defs.stages.common import data_errors_as_failures
from assets_defs.stages.training import (ASSETS as _TRAINING_ASSETS, POLICY_METHODS, policy_from_checkpoint,
                                        policy_trained)
from assets_defs.storage import OutputStore, RawData
from assets_defs.checkpoints import CheckpointIOManager
from pipeline.eval import BenchConfig, evaluate_policy, summarize, write_report
from pipeline.eval.data import TaskData
from pipeline.geometry.rig import rig_from_json
from pipeline.io.layout import read_meta

MISSING: dict[str, str] = {}
ASSETS: list = []

_TRAINED = {k.to_user_string() for a in _TRAINING_ASSETS for k in a.keys}
EVAL_METHODS = [m for m in POLICY_METHODS if f"policy_{m}" in _TRAINED]


def _task_session(context, raw: RawData, task: str) -> str:
    for kind, parts in (("robot", robot_demos), ("human", human_demos)):
        for demo in sorted(context.instance.get_dynamic_partitions(parts.name)):
            try:
                meta = read_meta(raw.path(), kind, demo)
            except Exception:  # a malformed demo is reported by its own assets
                continue
            if meta.task == task:
                return meta.calibration
    raise dg.Failure(description=f"no demo of task {task!r} names a calibration session [field=calibration]")


@dg.asset(
    deps=[f"policy_{m}" for m in EVAL_METHODS], partitions_def=tasks, group_name="evaluation",
    code_version="evaluation-v1", kinds={"mujoco", "json"},
)
def evaluation(context: dg.AssetExecutionContext, raw: RawData, store: OutputStore,
               checkpoint_io_manager: dg.ResourceParam[CheckpointIOManager],
               eval_settings: EvaluationSettings) -> dg.Output:
    """Success rate and failure modes of every trained policy over seeded closed-loop rollouts."""
    task = context.partition_key
    session = _task_session(context, raw, task)
    with data_errors_as_failures():
        rig = rig_from_json(store.read_json("camera_rig", session), store.asset_path("camera_rig", session, ".json"))
    folder = Path(store.asset_path("evaluation", task, "").path)
    data = TaskData(task=task, table=None, demos={}, rig=rig, folder=folder)
    cfg = BenchConfig(tasks=[task], seeds=1, rollouts=eval_settings.rollouts, videos=eval_settings.videos,
                      timeout_factor=eval_settings.timeout_factor, bench_seed=eval_settings.bench_seed,
                      progress=False)
    torch.set_num_threads(eval_settings.torch_threads)
    methods = [m for m in (eval_settings.methods or EVAL_METHODS) if m in EVAL_METHODS]
    out, rates, skipped = {}, {}, {}
    for method in methods:
        ckpt = load_checkpoint(checkpoint_io_manager.folder(dg.AssetKey(f"policy_{method}"), task))
        if not policy_trained(ckpt):  # e.g. policy_motiontracks on data without video
            skipped[method] = str(ckpt.config.get("reason", "not trained"))
            context.log.warning(f"{task} {method}: skipped, {skipped[method]}")
            continue
        policy = policy_from_checkpoint(ckpt)
        if "image_size" in ckpt.config:  # image-state policies: render the size they were trained on
            cfg.image_size = int(ckpt.config["image_size"])
        with data_errors_as_failures():
            ev = evaluate_policy(policy, data, cfg, method, 0, log=context.log.info)
        successes = int(sum(o["success"] for o in ev["outcomes"]))
        out[method] = {"0": {"successes": successes, "rollouts": len(ev["outcomes"]), **ev}}
        rates[method] = successes / max(len(ev["outcomes"]), 1)
        context.log.info(f"{task} {method}: {successes}/{len(ev['outcomes'])}")
    return dg.Output({"task": task, "methods": out, "config": {"rollouts": cfg.rollouts, "bench_seed": cfg.bench_seed}},
                     metadata={"success_rate": dg.MetadataValue.json(rates), "rollouts": cfg.rollouts,
                               "skipped": dg.MetadataValue.json(skipped)})


def _png_md(path: Path) -> dg.MetadataValue:
    encoded = base64.b64encode(path.read_bytes()).decode()
    return dg.MetadataValue.md(f"![{path.stem}](data:image/png;base64,{encoded})")


@dg.asset(
    deps=[dg.AssetDep("evaluation", partition_mapping=dg.AllPartitionMapping())], group_name="evaluation",
    code_version="report-v1", kinds={"markdown"},
)
def report(context: dg.AssetExecutionContext, store: OutputStore) -> dg.Output:
    """results.md + figures (pipeline.eval.report.write_report) over every evaluated task."""
    results = {"tasks": {}, "command": "dagster: materialize report", "config": {}}
    for task in sorted(context.instance.get_dynamic_partitions(tasks.name)):
        try:
            ev = store.read_json("evaluation", task)
        except FileNotFoundError:
            continue
        results["tasks"][task] = {"methods": ev["methods"], "classifier": {}, "data": {}}
        results["config"] = {**ev.get("config", {}), "seeds": 1}
    if not results["tasks"]:
        raise dg.Failure(description="no task has a stored evaluation [field=evaluation]")
    out_dir = Path(store.root().joinpath("artifacts", "report").path)
    with data_errors_as_failures():
        paths = write_report(results, out_dir)
    summary = summarize(results)
    metadata = {"report": dg.MetadataValue.md(paths["md"].read_text()),
                "report_path": dg.MetadataValue.path(str(paths["md"]))}
    for name, path in paths.items():
        if Path(path).suffix == ".png" and Path(path).is_file():
            metadata[f"plot/{name}"] = _png_md(Path(path))
    return dg.Output({"summary": summary, "files": {k: str(v) for k, v in paths.items()}}, metadata=metadata)


ASSETS.extend([evaluation, report])
