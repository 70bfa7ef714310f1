"""Shared by the asset-graph tests that run the main job on a temporary instance (test_assets_e2e,
test_dagster_flow): the CI-sized config, the asset lists, and event-log reads."""

import dagster as dg

from assets_defs.definitions import defs
from assets_defs.run import materialize_all
from pipeline.learning.methods import METHOD_TABLE

TINY = {"classifier.num_steps": 40, "policy.num_steps": 2, "policy.optim.warmup_steps": 1,
        "quality.min_classifier_accuracy": 0.0, "torch_threads": 1}
HUMAN_CHAIN = ["keypoints_2d", "keypoints_3d", "human_trajectory", "feasibility_replay", "object_state",
               "human_verdict"]
# Every row of the method table is an asset; no filtered list.
FAN_IN = ["task_demos", "training_chunks", "kstar_classifier", "kstar_annotations", "keypoint_chunks",
          *(spec.asset for spec in METHOD_TABLE.values())]
ALL_KEYS = sorted(defs.resolve_asset_graph().materializable_asset_keys, key=lambda k: k.to_user_string())


def run_main_job(world, **kw):
    """The main job in process on world/raw -> world/out, instance world/home, at the CI-sized config."""
    return materialize_all(world / "raw", world / "out", world / "home", mode="in_process", preset="ci",
                           overrides=TINY, log=lambda _: None, **kw)


def materialized_since(world, after_id):
    """{(asset, partition)} materialized after event-log storage id `after_id`, read from the event log."""
    out = set()
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        for key in ALL_KEYS:
            records = instance.fetch_materializations(
                dg.AssetRecordsFilter(asset_key=key, after_storage_id=after_id), limit=1000).records
            out |= {(key.to_user_string(), r.partition_key) for r in records}
    return out


def last_event_id(world):
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        return instance.event_log_storage.get_maximum_record_id() or 0
