"""camera_rig: one calibrated camera rig per calibration session."""


import dagster as dg
import matplotlib.pyplot as plt

from assets_defs.plots import plot_metadata
from assets_defs.raw import calibration_sessions
from assets_defs.stages.common import check_result, data_errors_as_failures, raw_data_version
from assets_defs.storage import OutputStore, RawData
from pipeline.geometry.calibration import CalibrationConfig, calibrate_session
from pipeline.io.layout import calibration_dir

MAX_RMS_PX = 1.0  # reprojection error above this means the rig would corrupt every 3D stage


def _reprojection_plot(result) -> plt.Figure:
    cams = list(result.per_camera)
    fig, ax = plt.subplots(figsize=(4, 2.5))
    x = range(len(cams))
    ax.bar([i - 0.2 for i in x], [result.per_camera[c].camera.rms_px for c in cams], 0.4, label="boards")
    ax.bar([i + 0.2 for i in x], [result.per_camera[c].anchor_rms_px for c in cams], 0.4, label="anchor")
    ax.axhline(MAX_RMS_PX, color="r", ls="--", lw=1)
    ax.set_xticks(list(x), cams)
    ax.set_ylabel("reprojection RMS (px)")
    ax.legend(fontsize=7)
    return fig


@dg.asset(
    partitions_def=calibration_sessions,
    deps=[dg.AssetKey("raw_calibration")],
    group_name="calibration",
    code_version="calibration-v1",
    kinds={"opencv", "json"},
    check_specs=[dg.AssetCheckSpec("calibration_error", asset="camera_rig", blocking=True,
                                   description=f"every camera's board RMS <= {MAX_RMS_PX} px")],
)
def camera_rig(context: dg.AssetExecutionContext, raw: RawData, store: OutputStore):
    """Intrinsics and base-frame extrinsics of every camera of one calibration session."""
    with data_errors_as_failures():
        result = calibrate_session(raw.path(), context.partition_key, CalibrationConfig())
    rig = result.rig.to_json()
    rms = {c: float(m.camera.rms_px) for c, m in result.per_camera.items()}
    version = raw_data_version(context, calibration_dir(raw.path(), context.partition_key))
    yield dg.Output(rig, data_version=version, metadata={
        "cameras": len(rig["cameras"]),
        "max_rms_px": max(rms.values()),
        "rms_px": dg.MetadataValue.json(rms),
        "joint_refinement_rms_px": dg.MetadataValue.json(result.joint_refinement),
        **plot_metadata(_reprojection_plot(result), f"camera_rig/{context.partition_key}_reprojection", store),
    })
    yield check_result("calibration_error", max(rms.values()) <= MAX_RMS_PX, max_rms_px=max(rms.values()),
                       threshold_px=MAX_RMS_PX)


ASSETS = [camera_rig]
