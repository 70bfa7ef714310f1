"""camera_rig: one calibrated camera rig per calibration session."""

import dagster as dg

from assets_defs.resources import RawData, Settings, Store
from assets_defs.stages.common import (check_result, check_spec, data_errors_as_failures, figure_metadata,
                                       raw_data_version, stage_asset)
from pipeline import figures, process
from pipeline.io.layout import calibration_dir


@stage_asset("camera_rig", kinds={"opencv", "json"},
             check_specs=[check_spec("camera_rig", "calibration_error",
                                     f"every camera's board RMS <= {process.MAX_CALIBRATION_RMS_PX} px", blocking=True)])
def camera_rig(context: dg.AssetExecutionContext, raw: RawData, store: Store, settings: Settings):
    """Intrinsics and base-frame extrinsics of every camera of one calibration session."""
    session = context.partition_key
    with data_errors_as_failures():
        result, check = process.calibrate(raw.path(), session, settings.config())
    yield dg.Output(result.rig.to_json(), data_version=raw_data_version(context, calibration_dir(raw.path(), session)),
                    metadata={"cameras": len(result.rig.cameras), "max_rms_px": check.figures["max_rms_px"],
                              "rms_px": dg.MetadataValue.json(check.figures["rms_px"]),
                              **{k: dg.MetadataValue.json(v) if isinstance(v, (dict, list)) else ("" if v is None else v)
                                 for k, v in result.metadata().items()},
                              **figure_metadata(figures.reprojection_bars(result, process.MAX_CALIBRATION_RMS_PX),
                                                f"camera_rig/{session}_reprojection", store.get())})
    yield check_result(check, session)
