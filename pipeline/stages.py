"""Every stage of the pipeline, declared once.

A `Stage` is one asset of the graph: what it is partitioned by, what it reads (other stages, raw sources and the
config paths), the revision of its code and where its output lives in the store. Everything else derives from
this table: the Dagster assets' code versions and partitions (`assets_defs/`), the bench's cache keys
(`pipeline.eval.bench_data`), the main job's config staleness (`assets_defs/run.py`) and the docs' table
(`stages_markdown`, in docs/pipeline.md).

Adding a per-demo stage: write its function in `pipeline/process.py`, declare it here, and its asset module in
`assets_defs/stages/` names it; nothing else lists stage names.

`version` groups assets that share one version: the human and robot twins of one stage (`object_state` /
`robot_object_state`, the two verdicts), the two chunk tables, and the policies (one per method, the method's
TrainConfig hashed too). `pipeline.config.stage_version(version, cfg)` is a Dagster code version and a bench
cache key at once.
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.learning.methods import METHOD_TABLE

# What a stage is partitioned by: one partition per raw folder, one per task, or none.
PARTITION_KINDS = ("calibration_session", "human_demo", "robot_demo", "task", "global")
LAYOUTS = ("table", "json", "model", "folder")  # <asset>/<p>.parquet, <asset>/<p>.json, <asset>/<p>/ (artifact)


@dataclass(frozen=True)
class Stage:
    asset: str  # the asset's name (and its folder in the output store), at most 18 characters
    partition: str  # one of PARTITION_KINDS
    group: str  # the Dagster group, which is also the job that runs it
    inputs: tuple[str, ...]  # the stages and raw sources it reads
    reads: tuple[str, ...]  # config paths it reads: a RunConfig field ("retarget") or a sub-field ("policy.diffusion")
    revision: int  # bump when the stage's *code* changes what it outputs (config changes are hashed)
    version: str = ""  # the version it shares with its twins (default: its own name)
    layout: str = "table"
    method: str = ""  # a policy's row of the method table
    description: str = ""

    def __post_init__(self) -> None:
        if self.partition not in PARTITION_KINDS:
            raise ValueError(f"stage {self.asset!r}: unknown partition kind {self.partition!r}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"stage {self.asset!r}: unknown layout {self.layout!r}")
        if len(self.asset) > 18:
            raise ValueError(f"stage {self.asset!r}: longer than the lineage graph's 18 characters")

    @property
    def version_key(self) -> str:
        return self.version or self.asset

    @property
    def per_demo(self) -> bool:
        return self.partition in ("human_demo", "robot_demo")


RAW_SOURCES = {"raw_calibration": "calibration_session", "raw_human_demo": "human_demo",
               "raw_robot_demo": "robot_demo"}

_PER_DEMO_STAGES = (
    Stage("camera_rig", "calibration_session", "calibration", ("raw_calibration",), ("calibration",), 2,
          layout="json", description="intrinsics and base-frame extrinsics of every camera of a session"),
    Stage("keypoints_2d", "human_demo", "human", ("raw_human_demo", "camera_rig"), ("ingest", "quality"), 1,
          description="validated, camera-synchronized 2D hand keypoints"),
    Stage("keypoints_3d", "human_demo", "human", ("keypoints_2d", "camera_rig"), ("triangulation",), 1,
          description="triangulated 3D hand keypoints in the robot base frame"),
    Stage("human_trajectory", "human_demo", "human", ("keypoints_3d",), ("retarget", "quality"), 2,
          description="retargeted Panda TCP pose + gripper"),
    Stage("feasibility_replay", "human_demo", "human", ("human_trajectory",), ("feasibility",), 1,
          description="IK + MuJoCo replay of the retargeted path: feasible or not, and why"),
    # Declared before object_state: the per-demo versions are hashed in declaration order (the bench data key).
    Stage("robot_trajectory", "robot_demo", "robot", ("raw_robot_demo",), ("robot", "quality"), 1,
          description="logged robot episode as the unified trajectory"),
    Stage("object_state", "human_demo", "human", ("raw_human_demo", "camera_rig", "human_trajectory"),
          ("perception", "quality"), 1, description="triangulated object points and masked images"),
    Stage("human_verdict", "human_demo", "human",
          ("keypoints_2d", "human_trajectory", "feasibility_replay", "object_state"), ("quality", "chunk"), 3,
          version="demo_verdict", description="usable for training or not, and why (incl. one chunk's frames)"),
    Stage("robot_object_state", "robot_demo", "robot", ("raw_robot_demo", "camera_rig", "robot_trajectory"),
          ("perception", "quality"), 1, version="object_state",
          description="triangulated object points and masked images"),
    Stage("robot_verdict", "robot_demo", "robot", ("robot_trajectory", "robot_object_state"), ("quality", "chunk"),
          3, version="demo_verdict", description="usable for training or not, and why (incl. one chunk's frames)"),
)
_FAN_IN_STAGES = (
    Stage("task_demos", "task", "training", ("human_verdict", "robot_verdict", "human_trajectory", "robot_trajectory",
                                             "object_state", "robot_object_state", "feasibility_replay"), (), 1,
          description="the task's demo manifest"),
    Stage("training_chunks", "task", "training", ("task_demos",), ("chunk", "quality"), 4,
          description="(state, action chunk) samples, low-dim state"),
    Stage("keypoint_chunks", "task", "training", ("task_demos",), ("chunk", "quality"), 4, version="training_chunks",
          description="the same samples with the keypoint state"),
    # The classifier noises chunks with the policy's own diffusion schedule.
    Stage("kstar_classifier", "task", "training", ("training_chunks",), ("classifier", "quality", "policy.diffusion"),
          2, layout="model", description="embodiment classifier c(k, A^k, s)"),
    Stage("kstar_annotations", "task", "training", ("training_chunks", "kstar_classifier"), ("kstar",), 1,
          description="k* per human chunk"),
)


def _policy_stage(method: str) -> Stage:
    spec = METHOD_TABLE[method]
    inputs = (spec.chunk_table, *(("kstar_annotations",) if spec.needs_kstar else ()))
    # pipeline.config.stage_version hashes the method's whole TrainConfig (RunConfig.train_config: policy, chunk
    # and, for the image-state method, image_policy) beside these; only the image-state method reads image_policy.
    reads = ("image_policy",) if spec.state_kind == "image" else ()
    return Stage(spec.asset, "task", "training", inputs, reads, 5, version="policy", layout="model", method=method,
                 description=spec.description)


_EVALUATION_STAGES = (
    Stage("evaluation", "task", "evaluation", tuple(METHOD_TABLE[m].asset for m in METHOD_TABLE), ("evaluation",), 1,
          layout="json", description="closed-loop success of every trained policy"),
    Stage("report", "global", "evaluation", ("evaluation",), (), 1, layout="json",
          description="results.md and figures over every evaluated task"),
    Stage("lerobot_dataset", "task", "export", ("training_chunks", "kstar_annotations"), (), 1, layout="folder",
          description="LeRobot v3.0 dataset of the trained-on demos (on demand)"),
)

STAGES: dict[str, Stage] = {s.asset: s for s in (*_PER_DEMO_STAGES, *_FAN_IN_STAGES,
                                                  *(_policy_stage(m) for m in METHOD_TABLE), *_EVALUATION_STAGES)}


def stage(asset: str) -> Stage:
    if asset not in STAGES:
        raise KeyError(f"no stage {asset!r}; declared: {sorted(STAGES)}")
    return STAGES[asset]


def versions() -> dict[str, Stage]:
    """Version key -> one stage that carries it (the twins of a version read the same config by construction)."""
    out: dict[str, Stage] = {}
    for s in STAGES.values():
        first = out.setdefault(s.version_key, s)
        if s.method:
            continue  # policies differ by method; the version hashes the method's TrainConfig
        if (first.reads, first.revision) != (s.reads, s.revision):
            raise ValueError(f"stages {first.asset!r} and {s.asset!r} share version {s.version_key!r} but read "
                             f"{first.reads} r{first.revision} and {s.reads} r{s.revision}")
    return out


def per_demo_versions() -> tuple[str, ...]:
    """The version keys of the per-demo stages (calibration excluded), in declaration order."""
    return tuple(dict.fromkeys(s.version_key for s in STAGES.values() if s.per_demo))


def stages_of(partition: str) -> list[Stage]:
    return [s for s in STAGES.values() if s.partition == partition]


def downstream(asset: str) -> list[str]:
    """Every stage that reads `asset`, directly or through others."""
    out, todo = [], [asset]
    while todo:
        current = todo.pop()
        for s in STAGES.values():
            if current in s.inputs and s.asset not in out:
                out.append(s.asset)
                todo.append(s.asset)
    return out


def stages_markdown() -> str:
    """The docs' stage table (docs/pipeline.md), generated from the declarations."""
    lines = ["| stage | partitions | group | reads stages | reads config | revision | output |",
             "|---|---|---|---|---|---|---|"]
    for s in STAGES.values():
        out = {"table": f"`{s.asset}/<p>.parquet`", "json": f"`{s.asset}/<p>.json`",
               "model": f"`{s.asset}/<p>/` (artifact)", "folder": f"`{s.asset}/<p>/`"}[s.layout]
        reads = ", ".join((*s.reads, *([f"the `{s.method}` TrainConfig (policy, chunk)"] if s.method else []))) or "-"
        lines.append(f"| `{s.asset}` | {s.partition} | {s.group} | {', '.join(s.inputs) or '-'} | {reads} | "
                     f"{s.revision} | {out} |")
    return "\n".join(lines)
