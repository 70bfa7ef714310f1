"""One config tree for the whole path from raw files to a policy, with named presets.

    cfg = load_config("main_job", {"policy.num_steps": 500})   # a preset plus dotted overrides
    cfg.retarget, cfg.chunk, cfg.policy ...                       # each stage reads its own part

The asset graph (`assets_defs`, preset from `XDIFF_PRESET`), `make demo` (`main_job`) and
`xdiff bench paper` (`paper`) all start from a preset here, so there is one set of names and
defaults. Every stage's cache key -- a Dagster `code_version`, a bench cache file name -- is
`stage_version(stage, cfg)`: a hash of the sub-configs the stage reads plus its code revision
in `CODE_REVISIONS`. A config change therefore re-runs exactly the stages that read it; only a
change of a stage's *code* needs its revision bumped here.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any, Mapping

from pipeline.geometry.calibration import CalibrationConfig
from pipeline.geometry.feasibility import FeasibilityConfig
from pipeline.geometry.keypoints import IngestConfig
from pipeline.geometry.retarget import RetargetConfig, RobotConfig
from pipeline.geometry.triangulation import TriangulationConfig
from pipeline import stages
from pipeline.learning.learning_config import (ChunkConfig, ClassifierConfig, EncoderConfig, KStarConfig,
                                               OptimConfig, TrainConfig, UNetConfig)
from pipeline.learning.image_chunks import track_proprio_dim
from pipeline.learning.methods import METHOD_TABLE


@dataclass(frozen=True)
class QualityConfig:
    """Per-demo data-quality rules: a demo failing an `error` rule never reaches training."""
    min_keypoint_coverage: float = 0.5  # share of frames with a detected hand, in the worst camera
    max_non_finite: float = 0.25  # share of frames without a pose
    max_ee_speed_m_s: float = 2.0  # faster than a Panda's TCP can move: a tracking or retargeting glitch
    min_object_visibility: float = 0.5  # warn: every task object triangulated in this share of frames
    min_feasible_rate: float = 0.1  # warn (per task): share of replayed human demos that are feasible
    min_classifier_accuracy: float = 0.6  # held-out balanced accuracy over the low-noise quarter of k


@dataclass(frozen=True)
class PerceptionConfig:
    stored_image_size: int = 96  # masked images stored per demo (pipeline.perception.observations.IMAGE_SIZE)
    policy_image_size: int = 48  # what the image-state policy sees (resized from the stored ones)


@dataclass
class ImagePolicyConfig:
    """The image-state method (motiontracks): its own budget, the CNN it needs."""
    num_steps: int = 6000
    batch_size: int = 64
    encoder_widths: list[int] = field(default_factory=lambda: [16, 32, 64])


@dataclass
class EvaluationConfig:
    rollouts: int = 20  # per policy, from the bench's seeded wide-distribution initial states
    videos: int = 1  # rollouts per policy saved as video + frame strip
    timeout_factor: float = 1.4
    bench_seed: int = 7  # evaluation initial states; fixed once, never tuned toward a method
    methods: list[str] = field(default_factory=list)  # empty: every method of the method table


@dataclass
class RunConfig:
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    ingest: IngestConfig = field(default_factory=IngestConfig)
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    retarget: RetargetConfig = field(default_factory=RetargetConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    feasibility: FeasibilityConfig = field(default_factory=FeasibilityConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    quality: QualityConfig = field(default_factory=QualityConfig)
    chunk: ChunkConfig = field(default_factory=ChunkConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    kstar: KStarConfig = field(default_factory=KStarConfig)
    # The policy recipe every method starts from (method, chunk and seed are set per asset / bench job).
    policy: TrainConfig = field(default_factory=TrainConfig)
    image_policy: ImagePolicyConfig = field(default_factory=ImagePolicyConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    torch_threads: int = 0  # 0: the CPU count
    train_nproc: int = 1  # > 1: policies train on that many processes (torchrun, pipeline.learning.distributed)

    def train_config(self, method: str, seed: int | None = None) -> TrainConfig:
        """The TrainConfig of one method: the policy recipe with this run's chunking and diffusion."""
        spec = METHOD_TABLE[method]
        cfg = copy.deepcopy(self.policy)
        cfg.method = method
        cfg.chunk = dataclasses.replace(self.chunk, state_kind=spec.state_kind)
        if seed is not None:
            cfg.seed = int(seed)
        if spec.state_kind == "image":
            # Motion Tracks: masked images + the gripper points in 2D per camera (one extra plane).
            cfg.num_steps, cfg.batch_size = self.image_policy.num_steps, self.image_policy.batch_size
            cfg.encoder = EncoderConfig(name="masked_image_proprio_cnn", output_dim=64,
                                        kwargs={"widths": list(self.image_policy.encoder_widths),
                                                "proprio_dim": track_proprio_dim(2)})
        return cfg


# --- presets --------------------------------------------------------------------------------------------------

def _paper() -> RunConfig:
    """The paper bench's validated CPU budget (docs/evaluation.md "Budget": 1500 policy steps left a robot-only
    push_plate policy at 0/5 on its own training distribution, 6000 steps at 5/6)."""
    return RunConfig(
        # The classifier reads each chunk turned to its heading and smoothed over 5 steps: chosen on the dev starts
        # (docs/learning.md, "Taken apart"; +7.5 points [1.5, 13.5] over the absolute frame, five tasks, session 11).
        classifier=ClassifierConfig(num_steps=1500, batch_size=256, progress=False, action_frame="yaw_aligned",
                                    smooth_window=5),
        policy=TrainConfig(num_steps=6000, batch_size=64, progress=False, unet=UNetConfig(down_dims=[32, 64, 128]),
                           optim=OptimConfig(lr=1e-3, warmup_steps=200)),
        # Motion Tracks' image encoder needs twice the low-dim budget: its dev curve rose to 6000 steps and is flat
        # from 9000 to 12000 (docs/evaluation.md, "The rule for Motion Tracks' budget", session 13).
        image_policy=ImagePolicyConfig(num_steps=12000),
        torch_threads=1)


def _main_job() -> RunConfig:
    """Sized for the main job on 2 cores (a smoke budget: results are for reading the flow, not for comparing
    methods). Short runs need lr 1e-3 (250 steps at lr 1e-4 with a 500-step warm-up left losses near 1)."""
    cfg = _paper()
    # The paper preset's classifier input (yaw_aligned + smooth 5); its held-out accuracy at this budget passes the
    # quality gate on the sample data (0.69 / 0.70 / 1.00 against 0.6, session 13, docs/learning.md).
    cfg.classifier = ClassifierConfig(num_steps=400, batch_size=64, hidden_dims=[128, 128], progress=False,
                                      action_frame="yaw_aligned", smooth_window=5)
    cfg.policy = TrainConfig(num_steps=150, batch_size=64, progress=False, unet=UNetConfig(down_dims=[32, 64, 128]),
                             optim=OptimConfig(lr=1e-3, warmup_steps=15))
    cfg.image_policy = ImagePolicyConfig(num_steps=60, batch_size=16)
    # A handful of simulated rollouts of the X-Diffusion policy per task, so the summary shows a success rate.
    cfg.evaluation = EvaluationConfig(rollouts=3, videos=1, methods=["xdiffusion"])
    cfg.torch_threads = 1  # one thread per run: the main job runs a task's training per core at once
    return cfg


def _ci() -> RunConfig:
    """Seconds per stage: for tests of the wiring, never for results."""
    cfg = _main_job()
    cfg.classifier = ClassifierConfig(num_steps=60, batch_size=32, hidden_dims=[32, 32], progress=False,
                                      action_frame="yaw_aligned", smooth_window=5)
    cfg.policy = TrainConfig(num_steps=30, batch_size=16, progress=False, unet=UNetConfig(down_dims=[16, 32]),
                             optim=OptimConfig(lr=1e-3, warmup_steps=5))
    cfg.image_policy = ImagePolicyConfig(num_steps=4, batch_size=4, encoder_widths=[4, 8])
    cfg.evaluation = EvaluationConfig(rollouts=1, videos=0, methods=["xdiffusion"])
    cfg.kstar = KStarConfig(num_draws=1)
    return cfg


PRESETS = {"paper": _paper, "main_job": _main_job, "ci": _ci}


def load_config(preset: str = "paper", overrides: Mapping[str, Any] | None = None) -> RunConfig:
    """A preset with dotted overrides, e.g. {"policy.num_steps": 100, "classifier.batch_size": 64}."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {sorted(PRESETS)}")
    cfg = PRESETS[preset]()
    for dotted, value in (overrides or {}).items():
        cfg = _override(cfg, dotted.split("."), value, dotted)
    return cfg


def _override(node: Any, path: list[str], value: Any, dotted: str) -> Any:
    if not dataclasses.is_dataclass(node) or path[0] not in {f.name for f in dataclasses.fields(node)}:
        raise ValueError(f"config has no field {dotted!r}")
    current = getattr(node, path[0])
    new = value if len(path) == 1 else _override(current, path[1:], value, dotted)
    if isinstance(current, tuple) and isinstance(new, list):
        new = tuple(new)
    return dataclasses.replace(node, **{path[0]: new})


def as_dict(cfg: Any) -> Any:
    return dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else cfg


# --- versions -------------------------------------------------------------------------------------------------

# Derived from the stage declarations (pipeline/stages.py): the code revision and the config paths of each version.
CODE_REVISIONS = {key: st.revision for key, st in stages.versions().items()}
STAGE_CONFIG = {key: st.reads for key, st in stages.versions().items()}


def config_hash(*parts: Any) -> str:
    blob = json.dumps([as_dict(p) for p in parts], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:10]


def config_part(cfg: RunConfig, path: str) -> Any:
    """The value at a dotted config path ("retarget", "policy.diffusion")."""
    node: Any = cfg
    for name in path.split("."):
        node = getattr(node, name)
    return node


def stage_version(stage: str, cfg: RunConfig, method: str | None = None) -> str:
    """`<stage>-r<code revision>-<hash of the config it reads>`: a Dagster code_version and a bench cache key.
    `stage` is a version key of pipeline.stages (an asset name, or the version its twins share: "policy" with a
    method, "demo_verdict", "object_state", "training_chunks")."""
    if stage not in STAGE_CONFIG:
        raise KeyError(f"no stage version {stage!r}; declared: {sorted(STAGE_CONFIG)}")
    # A policy hashes what its own declaration reads (the policies share one version key but not their reads: only
    # the image-state method reads image_policy) and the method's TrainConfig, less what does not change the weights.
    paths = STAGE_CONFIG[stage] if method is None else stages.stage(METHOD_TABLE[method].asset).reads
    parts = [config_part(cfg, path) for path in paths]
    if method is not None:
        train = as_dict(cfg.train_config(method))
        for key in ("progress", "log_every", "checkpoint_every", "num_threads", "seed"):
            train.pop(key)
        parts.append(train)
    return f"{stage}-r{CODE_REVISIONS[stage]}-{config_hash(*parts)}"


def asset_version(asset: str, cfg: RunConfig) -> str:
    """The stage version of one declared asset (its twins and method resolved): its Dagster code_version."""
    st = stages.stage(asset)
    return stage_version(st.version_key, cfg, st.method or None)


def changed_stages(before: RunConfig, after: RunConfig) -> list[str]:
    """The declared assets whose version differs between two configs: what a config change stales (their
    downstream follows from the graph)."""
    return [asset for asset in stages.STAGES if asset_version(asset, before) != asset_version(asset, after)]
