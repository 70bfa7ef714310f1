"""What every stage asset shares: the asset built from its declaration (`stage_asset`), pipeline Checks as asset
check results, DataErrors as step failures, the rig of a demo's session, explicit data versions of the per-demo
roots, and figures as metadata."""

from __future__ import annotations

import base64
import contextlib
import hashlib
import inspect
import io
import warnings
from pathlib import Path
from typing import Callable, Iterator

import dagster as dg
import matplotlib.pyplot as plt

from assets_defs import partitions
from assets_defs.resources import DEFINITIONS_CONFIG
from pipeline.config import asset_version
from pipeline.stages import RAW_SOURCES, STAGES, stage
from pipeline.errors import DataError, refusal
from pipeline.geometry.rig import rig_from_json
from pipeline.io.folder_hash import content_hash
from pipeline.quality import ERROR, Check

ALL_PARTITIONS = dg.AllPartitionMapping()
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


def partition_mapping(asset: str, upstream: str) -> dg.PartitionMapping | None:
    """How `asset` reads a declared input: partition for partition within one partition kind (a raw demo folder
    and its stages, a task's fan-in), every partition of the input across kinds (a demo reads its session's
    camera_rig among all sessions'; a task's manifest reads every demo, Dagster 1.13 having no mapping from a
    dynamic demo partition to the task it names; the report reads every task's evaluation)."""
    own = stage(asset).partition
    theirs = RAW_SOURCES[upstream] if upstream in RAW_SOURCES else stage(upstream).partition
    return None if theirs in (own, "global") else ALL_PARTITIONS


# What stage_asset fills from the declaration; an asset module never passes them.
DECLARED_KWARGS = ("name", "partitions_def", "group_name", "code_version", "deps")


def stage_asset(name: str, **kwargs) -> Callable[[Callable], dg.AssetsDefinition]:
    """@dg.asset built from the stage's declaration (pipeline.stages): its name, partitions (PARTITIONS by the
    stage's partition kind), group, code version (`code_version`) and dependencies. A declared input the function
    reads as a parameter (or through `ins`) is an input, with the partition mapping its kind implies
    (`partition_mapping`); every other declared input, raw sources included, is a dep. The description is the
    function's docstring, else `description=`, else the stage's declared description.
    kwargs: the Dagster-only rest (check_specs, kinds, ins, io_manager_key, ...)."""
    st = stage(name)
    taken = sorted(set(kwargs) & set(DECLARED_KWARGS))
    if taken:
        raise TypeError(f"stage_asset({name!r}): {taken} derive from its declaration (pipeline.stages)")

    def decorate(fn: Callable) -> dg.AssetsDefinition:
        ins = dict(kwargs.get("ins") or {})
        read = {(spec.key.to_user_string() if spec.key else param): param for param, spec in ins.items()}
        read.update({p: p for p in inspect.signature(fn).parameters if p in STAGES and p not in ins})
        undeclared = sorted(set(read) - set(st.inputs))
        if undeclared:
            raise ValueError(f"asset {name!r} reads {undeclared}, which pipeline.stages does not declare as its inputs")
        for upstream, param in read.items():
            mapping = partition_mapping(name, upstream)
            if mapping is None:
                continue
            if param in ins and ins[param].partition_mapping is None:
                raise ValueError(f"asset {name!r} reads {upstream!r}, of another partition kind: give "
                                 f"ins[{param!r}] partition_mapping={type(mapping).__name__}()")
            ins.setdefault(param, dg.AssetIn(partition_mapping=mapping))
        if inspect.getdoc(fn) and kwargs.get("description"):
            raise TypeError(f"stage_asset({name!r}): a docstring and description=; keep one")
        options = {**kwargs, **({"ins": ins} if ins else {})}
        if not inspect.getdoc(fn):  # else Dagster's own: the docstring
            options["description"] = kwargs.get("description") or st.description
        deps = [dg.AssetDep(i, partition_mapping=partition_mapping(name, i)) for i in st.inputs if i not in read]
        return dg.asset(name=name, partitions_def=partitions_of(name), group_name=st.group,
                        code_version=code_version(name), deps=deps, **options)(fn)

    return decorate


@contextlib.contextmanager
def data_errors_as_failures() -> Iterator[None]:
    """Turn a DataError into a step Failure whose message and metadata name the file and field (no traceback)."""
    try:
        yield
    except DataError as exc:
        meta = {k: v for k, v in {"file": exc.path, "field": exc.field, "demo": exc.demo}.items() if v}
        raise dg.Failure(description=str(exc), metadata=meta, allow_retries=False) from None


def check_spec(asset: str, name: str, description: str, blocking: bool = False) -> dg.AssetCheckSpec:
    """Per-demo checks do not block: a failed one is data (the demo's verdict row keeps it out of training) and
    the run stays green. Only a bad camera rig, which would corrupt every demo of its session, blocks.
    The check is partitioned as its asset is declared, so each check result is stored for its partition and the
    Checks tab shows every demo's latest result; Dagster requires the check's partitions to equal the asset's."""
    with warnings.catch_warnings():  # partitioned checks are a "preview" in Dagster 1.13
        warnings.simplefilter("ignore")
        return dg.AssetCheckSpec(name, asset=asset, blocking=blocking, description=description,
                                 partitions_def=partitions_of(asset))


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
