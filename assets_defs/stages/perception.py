"""Per demo (human and robot): object_state / robot_object_state from the raw demo videos (one factory, two
partition sets). The masked images go beside it under <outputs>/observations/<asset>/<demo>.parquet; a demo
without video gets an empty table and a warning."""

import dagster as dg
import numpy as np
import pandas as pd

from assets_defs.resources import RawData, Settings, Store
from assets_defs.stages.common import (check_result, check_spec, data_errors_as_failures, figure_metadata,
                                       raw_data_version, session_rig, stage_asset)
from pipeline import figures, process
from pipeline.io.layout import demo_dir, read_meta
from pipeline.learning.dataset import OBJECT_STATE_ASSET, TRAJECTORY_ASSET, observations_asset


def _object_state_asset(embodiment: str):
    name = OBJECT_STATE_ASSET[embodiment]

    @stage_asset(name, ins={"trajectory": dg.AssetIn(TRAJECTORY_ASSET[embodiment])}, kinds={"opencv", "parquet"},
                 check_specs=[check_spec(name, "object_visibility", "every task object is triangulated often enough")],
                 description=f"Task-object points per frame of a {embodiment} demo (segmented in every camera, "
                             "triangulated), and masked images with the gripper drawn in.")
    def _asset(context: dg.AssetExecutionContext, trajectory: pd.DataFrame, raw: RawData, store: Store,
               settings: Settings):
        with data_errors_as_failures():
            meta = read_meta(raw.path(), embodiment, context.partition_key)
        rig, rig_hash = session_rig(store.get(), meta.calibration, meta.demo_id)
        with data_errors_as_failures():
            result, check = process.perceive_objects(raw.path(), meta, rig, trajectory, settings.config())
        version = raw_data_version(context, demo_dir(raw.path(), embodiment, meta.demo_id), rig_hash)
        if result is None:
            empty = pd.DataFrame({"demo": pd.Series([], dtype=str), "frame": pd.Series([], dtype=np.int32)})
            yield dg.Output(empty, data_version=version, metadata={"has_video": False})
        else:
            path = store.get().write_table(observations_asset(embodiment), meta.demo_id, result.observations)
            yield dg.Output(result.object_state, data_version=version, metadata={
                "has_video": True, "visibility": dg.MetadataValue.json(check.figures["visibility"]),
                "observations_uri": dg.MetadataValue.path(str(path)),
                **figure_metadata(figures.masked_image_strip(result.observations, meta.demo_id),
                                  f"{name}/{meta.demo_id}_masked", store.get())})
        yield check_result(check, meta.demo_id)

    return _asset


object_state = _object_state_asset("human")
robot_object_state = _object_state_asset("robot")
