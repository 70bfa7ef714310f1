"""Per task: evaluation (closed-loop simulator rollouts of every policy_<method>, pipeline.eval.bench); over all
tasks: report (pipeline.eval.report.write_report), with its Markdown and plots as metadata."""

import base64
from pathlib import Path

import dagster as dg
import torch

from assets_defs.partitions import human_demos, robot_demos, tasks
from assets_defs.resources import ModelIOManager, RawData, Settings, Store
from assets_defs.stages.common import data_errors_as_failures, session_rig, stage_asset
from pipeline.eval import BenchConfig, summarize, write_report
from pipeline.eval.report import inline_images, stored_task_results
from pipeline.eval.bench import evaluate_stored_policies
from pipeline.io.layout import read_meta
from pipeline.learning.dataset import VERDICT_ASSET
from pipeline.learning.methods import DERIVED_METHODS, METHOD_TABLE


def _task_session(context, raw: RawData, store: Store, task: str) -> str:
    """The calibration session of the task's demos (from their verdict rows' demos' meta)."""
    for kind, parts in (("robot", robot_demos), ("human", human_demos)):
        ds = store.get().dataset(VERDICT_ASSET[kind], context.instance.get_dynamic_partitions(parts.name))
        rows = ds.to_table(columns=["demo", "task"]).to_pylist() if ds is not None else []
        for row in rows:
            if row["task"] == task:
                return read_meta(raw.path(), kind, row["demo"]).calibration
    raise dg.Failure(description=f"no processed demo of task {task!r} names a calibration session [field=calibration]")


@stage_asset("evaluation", kinds={"mujoco", "json"})
def evaluation(context: dg.AssetExecutionContext, raw: RawData, store: Store, settings: Settings,
               model_io_manager: dg.ResourceParam[ModelIOManager]) -> dg.Output:
    """Success rate and failure modes of every trained policy over seeded closed-loop rollouts, and of DemoDiffusion's
    SDEdit form (robot-only's policy denoising each start's own retargeted human demo)."""
    task, ev_cfg = context.partition_key, settings.config().evaluation
    rig, _ = session_rig(store.get(), _task_session(context, raw, store, task))
    bench = BenchConfig(tasks=[task], seeds=1, rollouts=ev_cfg.rollouts, videos=ev_cfg.videos,
                        timeout_factor=ev_cfg.timeout_factor, bench_seed=ev_cfg.bench_seed, progress=False,
                        image_size=settings.config().perception.policy_image_size, preset=settings.preset,
                        overrides=dict(settings.overrides or {}))
    torch.set_num_threads(settings.config().torch_threads or torch.get_num_threads())
    folder = Path(store.get().folder("evaluation", task).path)
    with data_errors_as_failures():
        out, rates, skipped = evaluate_stored_policies(lambda m: model_io_manager.folder(METHOD_TABLE[m].asset, task),
                                                       ev_cfg.methods or [*METHOD_TABLE, *DERIVED_METHODS], task, rig, folder, bench,
                                                       log=context.log.info)
    return dg.Output({"task": task, "methods": out, "skipped": skipped,
                      "config": {"rollouts": bench.rollouts, "bench_seed": bench.bench_seed}},
                     metadata={"success_rate": dg.MetadataValue.json(rates), "rollouts": bench.rollouts,
                               "skipped": dg.MetadataValue.json(skipped)})


def _png_md(path: Path) -> dg.MetadataValue:
    return dg.MetadataValue.md(f"![{path.stem}](data:image/png;base64,{base64.b64encode(path.read_bytes()).decode()})")


def _not_evaluated(evaluated: dict) -> dict[str, str]:
    """Method -> why no task has its rollouts: why the evaluation skipped it, else it is not in the preset's
    evaluation.methods."""
    rolled_out = {m for ev in evaluated.values() for m in ev["methods"]}
    out = {}
    for m in (m for m in [*METHOD_TABLE, *DERIVED_METHODS] if m not in rolled_out):
        skipped = sorted({ev.get("skipped", {}).get(m) for ev in evaluated.values()} - {None})
        out[m] = "; ".join(skipped) if skipped else "not in the preset's evaluation.methods"
    return out


@stage_asset("report", kinds={"markdown"})
def report(context: dg.AssetExecutionContext, store: Store, settings: Settings) -> dg.Output:
    """results.md + figures over every evaluated task, from what the main job ran: its rollouts (evaluation), k* and
    the classifier's accuracy (kstar_annotations, kstar_classifier) with the pipeline's replay labels, and the demo
    counts (task_demos, training_chunks). The Markdown, figures inline, is this asset's `report` metadata; a section
    this run could not fill (e.g. a comparison of methods the preset does not roll out) says so."""
    outputs = store.get()
    evaluated = {t: outputs.read_json("evaluation", t) for t in sorted(context.instance.get_dynamic_partitions(
        tasks.name)) if outputs.exists("evaluation", t, ".json")}
    if not evaluated:
        raise dg.Failure(description="no task has a stored evaluation [field=evaluation]")
    config = {**next(iter(evaluated.values()))["config"], "seeds": 1, "preset": settings.preset,
              "overrides": settings.overrides or {}, "split": "dev"}
    with data_errors_as_failures():
        results = {"command": "dagster: materialize report (the main job's last step)", "config": config,
                   "title": "Main job results", "source": "the `report` asset over the main job's stored outputs",
                   "labels": "pipeline replay",
                   "not_evaluated": _not_evaluated(evaluated),
                   "tasks": {t: {"methods": ev["methods"], **stored_task_results(outputs, t)}
                             for t, ev in evaluated.items()}}
        folder = Path(outputs.root.joinpath("artifacts", "report").path)
        paths = write_report(results, folder)
    markdown = inline_images(paths["md"].read_text(), folder)
    metadata = {"report": dg.MetadataValue.md(markdown), "report_path": dg.MetadataValue.path(str(paths["md"]))}
    metadata.update({f"plot/{name}": _png_md(Path(p)) for name, p in paths.items() if Path(p).suffix == ".png"})
    missing = [name for name in ("usable", "gain", "classifier") if name not in paths]
    if missing:
        metadata["plots_not_drawn"] = dg.MetadataValue.md(
            "Not drawn in this run (the report's sections say why): " + ", ".join(f"`plot/{m}`" for m in missing))
    return dg.Output({"summary": summarize(results), "files": {k: str(v) for k, v in paths.items()}}, metadata=metadata)
