"""What every stage asset shares: pipeline Checks as asset check results, DataErrors as step failures, the rig of
a demo's session, explicit data versions of the per-demo roots, and figures as metadata."""

from __future__ import annotations

import base64
import contextlib
import hashlib
import io
import warnings
from pathlib import Path
from typing import Iterator

import dagster as dg
import matplotlib.pyplot as plt

from assets_defs import partitions
from assets_defs.resources import DEFINITIONS_CONFIG
from pipeline.config import asset_version
from pipeline.stages import stage
from pipeline.errors import DataError, refusal
from pipeline.geometry.rig import rig_from_json
from pipeline.io.folder_hash import content_hash
from pipeline.quality import ERROR, Check

ALL_SESSIONS = dg.AllPartitionMapping()
RIG_DEP = dg.AssetDep("camera_rig", partition_mapping=ALL_SESSIONS)
# Output(data_version=...) is "beta" in Dagster 1.13; it is the documented way to state a version.
warnings.filterwarnings("ignore", message=r".*`data_version`.*", category=Warning)


# The Dagster partitions of each partition kind of pipeline.stages.
PARTITIONS = {"calibration_session": partitions.calibration_sessions, "human_demo": partitions.human_demos,
              "robot_demo": partitions.robot_demos, "task": partitions.tasks, "global": None}


def code_version(asset: str) -> str:
    """The asset's code_version: its stage version (code revision + hash of the config it reads) under the
    definitions' config (assets_defs.resources.DEFINITIONS_CONFIG)."""
    return asset_version(asset, DEFINITIONS_CONFIG)


def partitions_of(asset: str) -> dg.PartitionsDefinition | None:
    """The partition set a stage is declared with (pipeline.stages)."""
    return PARTITIONS[stage(asset).partition]


@contextlib.contextmanager
def data_errors_as_failures() -> Iterator[None]:
    """Turn a DataError into a step Failure whose message and metadata name the file and field (no traceback)."""
    try:
        yield
    except DataError as exc:
        meta = {k: v for k, v in {"file": exc.path, "field": exc.field, "demo": exc.demo}.items() if v}
        raise dg.Failure(description=str(exc), metadata=meta, allow_retries=False) from None


def check_spec(asset: str, name: str, description: str, blocking: bool = False,
               partitions_def: dg.PartitionsDefinition | None = None) -> dg.AssetCheckSpec:
    """Per-demo checks do not block: a failed one is data (the demo's verdict row keeps it out of training) and
    the run stays green. Only a bad camera rig, which would corrupt every demo of its session, blocks.
    partitions_def: the asset's (default: its declared one), so each check result is stored for its partition and
    the Checks tab shows every demo's latest result; Dagster requires the check's to equal the asset's."""
    with warnings.catch_warnings():  # partitioned checks are a "preview" in Dagster 1.13
        warnings.simplefilter("ignore")
        return dg.AssetCheckSpec(name, asset=asset, blocking=blocking, description=description,
                                 partitions_def=partitions_def or partitions_of(asset))


def check_result(check: Check, partition: str | None = None) -> dg.AssetCheckResult:
    figures = {k: (v if isinstance(v, (int, float, str, bool)) else dg.MetadataValue.json(v))
               for k, v in check.figures.items()}
    return dg.AssetCheckResult(
        check_name=check.name, passed=bool(check.passed), description=check.reason,
        severity=dg.AssetCheckSeverity.ERROR if check.severity == ERROR else dg.AssetCheckSeverity.WARN,
        metadata={"reason": check.reason, **({"demo": partition} if partition else {}), **figures})


def raw_data_version(context: dg.AssetExecutionContext, folder: Path, *extra: str) -> dg.DataVersion:
    """hash(code version, folder content, extra): Dagster does not fold the observed versions of a partitioned
    source asset into its downstream versions, so the per-demo roots state theirs explicitly."""
    code = context.assets_def.code_versions_by_key[context.asset_key] or ""
    digest = hashlib.sha256("\0".join([code, content_hash(folder), *extra]).encode()).hexdigest()
    return dg.DataVersion(digest[:32])


def session_rig(store, session: str, demo: str | None = None):
    """(Rig, sha256 of its JSON) of a calibration session's materialized camera_rig; `demo`: who asks (named in the
    failure)."""
    path = store.asset_path("camera_rig", session, ".json")
    if not path.exists():
        raise dg.Failure(description=refusal(f"camera_rig of calibration session {session!r} is not materialized "
                                              f"(materialize calibration_job for it first)", demo=demo,
                                              file=str(path), field="calibration"),
                         metadata={k: v for k, v in {"demo": demo, "file": str(path), "field": "calibration"}.items()
                                   if v})
    with data_errors_as_failures():
        return rig_from_json(store.read_json("camera_rig", session), str(path)), hashlib.sha256(path.read_bytes()).hexdigest()


def figure_metadata(fig, name: str, store=None) -> dict[str, dg.MetadataValue]:
    """`plot/<name>` (an inline PNG in Markdown) and, with a store, `plot/<name>_path` (the PNG under artifacts/).

    The figure is titled with what it shows ("<asset> · <partition>", above its own title) and rendered at
    least 640 px wide, whatever its figsize, so it reads in the UI's Markdown view."""
    min_px, dpi = 640, 100  # min_px: the PNG's width after the tight crop
    asset, _, partition = name.partition("/")
    label = f"{asset} · {partition}" if partition else asset
    own = fig.get_suptitle()
    fig.suptitle(f"{label}\n{own}" if own else label, fontsize=10)
    with warnings.catch_warnings():  # 3D axes: tight_layout warns and keeps their layout
        warnings.simplefilter("ignore")
        fig.tight_layout()
    for _ in range(3):
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=dpi, bbox_inches="tight")
        png = buffer.getvalue()
        width = int.from_bytes(png[16:20], "big")  # the PNG header's IHDR width
        if width >= min_px:
            break
        dpi = int(dpi * min_px / max(width, 1)) + 1
    plt.close(fig)
    out = {f"plot/{name}": dg.MetadataValue.md(f"![{name}](data:image/png;base64,{base64.b64encode(png).decode()})")}
    if store is not None:
        out[f"plot/{name}_path"] = dg.MetadataValue.path(str(store.write_artifact(f"{name}.png", png)))
    return out
