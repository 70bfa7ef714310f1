"""Per task: lerobot_dataset, the task's trained-on demos (robot and retargeted human) as a LeRobot v3.0 dataset
with X-Diffusion's k* per frame (pipeline.interop, docs/interop.md). In its own `export_job`."""

import dagster as dg

from assets_defs.resources import RawData, Store
from assets_defs.stages.common import data_errors_as_failures, stage_asset
from pipeline.interop.lerobot_dataset import ExportConfig, export_lerobot
from pipeline.interop.sources import pipeline_episodes


@stage_asset("lerobot_dataset", kinds={"parquet", "video"})
def lerobot_dataset(context: dg.AssetExecutionContext, raw: RawData, store: Store) -> dg.MaterializeResult:
    """LeRobot v3.0 dataset of the demos training_chunks kept (observation.state = q_t, action, camera videos,
    embodiment, demo id and k* columns; k* = -1 where the task has no stored kstar_annotations), under
    <outputs>/lerobot_dataset/<task>/.

    On demand only: the main job (`make demo`) does not run it (encoding the videos takes minutes per task), so it
    shows as never materialized until you ask for it. In the UI: this asset's Materialize button, pick the task
    partitions (or `export_job` in the Launchpad); from a shell: `xdiff export lerobot --task push_plate --out DIR`
    (the same export, outside Dagster) or `DAGSTER_HOME=$PWD/data/dagster_home dagster asset materialize -m
    assets_defs.definitions --select lerobot_dataset --partition push_plate`."""
    task, outputs = context.partition_key, store.get()
    kept = set(outputs.read_frame("training_chunks", task, columns=["demo"])["demo"])
    with data_errors_as_failures():
        episodes, kstar, errors = pipeline_episodes(task, raw.path(), outputs.root.path)
        summary = export_lerobot([e for e in episodes if e.demo_id in kept], outputs.folder("lerobot_dataset", task).path,
                                 task=task, kstar=kstar, config=ExportConfig(overwrite=True))
    return dg.MaterializeResult(metadata={
        "dagster/uri": dg.MetadataValue.path(str(summary.path)), "episodes": summary.episodes,
        "frames": summary.frames, "megabytes": summary.total_bytes / 1e6,
        "not_exported": dg.MetadataValue.json({**errors, **{e.demo_id: "excluded from training" for e in episodes
                                                            if e.demo_id not in kept}})})
