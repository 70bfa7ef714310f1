"""The paper comparison: train every method on every task over several training seeds and evaluate
each policy with closed-loop rollouts from the same seeded wide-distribution initial states.

    results = run_paper_bench(BenchConfig(...))      # cached per (task, method, seed); resumes
    write_report(results, "docs")                    # pipeline.eval.report

Data per task (fixed, as in the paper): 5 robot demos from the narrow distribution and 100 human
demos from the wide one, generated once into `cache_dir/<task>` and reused by every method and
seed. Human demos go through the pipeline's own geometry chain (calibration, ingestion,
triangulation, retargeting, feasibility replay); `filtered` uses the pipeline's replay verdicts,
never the simulator's labels, which only feed the report's classifier figure.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Optional

import cv2
import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from pipeline.errors import DataError
from pipeline.io import atomic
from pipeline.config import RunConfig, config_hash, load_config, stage_version
from pipeline.learning import ChunkSet, annotate_kstar, train_classifier
from pipeline.learning.kstar import KStarResult
from pipeline.learning.methods import DERIVED_METHODS, METHOD_TABLE, METHODS
from pipeline.learning.policy import DiffusionPolicy, policy_trained, record_execution
from pipeline.learning.store_training import train_from_store
from pipeline.learning.training import checkpoint_sidecar, load_checkpoint, train_method
from pipeline.eval.bench_data import SIM_VERSION, TaskData, mp_daemon, per_demo_version, prepare_task_data
from pipeline.eval.expert_replay import expert_replay
from pipeline.eval.ledger import Ledger
from pipeline.eval.report import calibration_summary, git_revision
from pipeline.eval.sdedit import S_STAR_FRACTION, evaluate_sdedit
from pipeline.eval.statistics import auroc, auroc_interval
from pipeline.eval.starts import initial_state
from pipeline.runtime.config import IMAGE_ROLLOUT_REVISION, V5_GRIPPER_HYSTERESIS, RolloutConfig
from pipeline.runtime.episode import run_rollouts_batched
from pipeline.sim.episodes import run_robot_expert
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task, implemented_tasks

PAPER_TASKS = ("push_plate", "pan_on_plate", "close_drawer", "mug_on_rack", "bottle_upright")
BENCH_SEED = 7  # dev starts (the seed every earlier result and choice was made on)
TEST_SEED = 1007  # held-out test starts of bench v4, drawn once, for the final report only
# Bench v5's test starts (docs/evaluation.md, "Bench v5", section 4): zlib.crc32(b"xdiff bench v5 test starts"),
# fixed before any v5 run; no v4 run used it (tests/test_bench_v5.py: its starts share no value with seed 7 or 1007).
TEST_SEED_V5 = 300506280
# 4: the v4 bench (its demos and executor; its results are history, docs/history/v4/); 5: docs/evaluation.md "Bench v5": human demos of
# GenerateConfig.human_version 5, the gripper hysteresis V5_GRIPPER_HYSTERESIS, the measured finger width in q_t
# (ChunkConfig.measured_width), the expert-replay calibration point and the test starts TEST_SEED_V5.
BENCH_VERSIONS = (4, 5)


def default_tasks() -> list[str]:
    have = set(implemented_tasks())
    return [t for t in PAPER_TASKS if t in have]


@dataclass
class BenchConfig:
    tasks: list[str] = field(default_factory=default_tasks)
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    seeds: int = 3  # training seeds 0..seeds-1
    # Fewer seeds for some methods, e.g. {"pointpolicy": 1} (issue 13: the secondary baselines at one seed);
    # a method not named here gets `seeds`. Paired comparisons use the seeds both methods have.
    method_seeds: dict = field(default_factory=dict)
    rollouts: int = 50
    robot_demos: int = 5
    human_demos: int = 100
    data_seed: int = 0
    bench_seed: int = BENCH_SEED  # the dev starts: every choice of budget, sampler or threshold was made on them
    # The held-out test starts: only for the final report, never for a choice. None: the bench version's own
    # (v4: TEST_SEED, v5: TEST_SEED_V5); bench v5 refuses the starts v4 has looked at.
    test_seed: Optional[int] = None
    split: str = "dev"  # which starts the rollouts use: "dev" or "test"
    calibration: bool = True  # also report the expert ceiling, robot-only on its narrow starts, and the oracle
    oracle_demos: int = 25  # wide-distribution robot demos the oracle Diffusion Policy trains on
    # Everything the pipeline does (geometry, perception, chunks, classifier, k*, policy budgets) comes from one
    # pipeline.config preset plus dotted overrides, the same tree the asset graph uses.
    preset: str = "paper"
    overrides: dict = field(default_factory=dict)
    image_size: int = 48  # masked-image side per camera the image-state policy sees (rollout observer)
    num_threads: int = 1
    workers: int = 0  # sim generation processes (0: up to 4)
    jobs: int = 1  # (task, method, seed) jobs trained and evaluated in parallel processes
    videos: int = 2  # rollouts per (task, method, seed 0) saved as video + frame strip
    cache_dir: str = "data/bench"
    ledger_dir: str = ""  # committed per-job outcomes and summaries (pipeline.eval.ledger); "" = off
    timeout_factor: float = 1.4
    track_smooth_window: int = RolloutConfig.track_smooth_window  # Motion Tracks' plan lifting (RolloutConfig)
    # Steps between the partial checkpoints a bench training writes in its policy folder (RESUME_FILE), so a job
    # killed part-way (a session's end, a crash) resumes there with the same result; 0: none. Not in any key.
    checkpoint_every: int = 500
    progress: bool = True
    # BENCH_VERSIONS: 4 (default) keeps v4's cache path and behaviour; the version enters the data, classifier and
    # policy keys, and a version other than 4 keeps its data under cache_dir/v<version>.
    bench_version: int = 4

    def __post_init__(self) -> None:
        if self.bench_version not in BENCH_VERSIONS:
            raise ValueError(f"bench_version must be one of {BENCH_VERSIONS}, got {self.bench_version!r}")
        if self.test_seed is None:
            self.test_seed = TEST_SEED if self.bench_version == 4 else TEST_SEED_V5
        if self.bench_version != 4 and int(self.test_seed) in (TEST_SEED, int(self.bench_seed)):
            raise ValueError(f"bench v{self.bench_version}'s test starts must be a seed no earlier run looked at "
                             f"(default TEST_SEED_V5 = {TEST_SEED_V5}), not {self.test_seed}")

    @property
    def human_version(self) -> int:
        """The simulated human of the bench's demos (pipeline.sim.generate.GenerateConfig.human_version)."""
        return 4 if self.bench_version == 4 else 5

    @property
    def cache_root(self) -> Path:
        """Where the bench's data, policies and results live: cache_dir (v4), cache_dir/v<version> (later versions,
        whose generated demos differ: a shared folder would regenerate one version's demos over the other's)."""
        root = Path(self.cache_dir)
        return root if self.bench_version == 4 else root / f"v{self.bench_version}"

    def execution_options(self) -> dict:
        """RolloutConfig fields of the bench's executor beyond v4's defaults (v5: the gripper hysteresis); a policy
        the bench trains records them in its artifact (policy.record_execution)."""
        return {} if self.bench_version == 4 else dict(V5_GRIPPER_HYSTERESIS)

    def rollout_config(self, **fields) -> RolloutConfig:
        """The executor every rollout of this bench uses (evaluate_policy, the calibration points, SDEdit)."""
        base = dict(timeout_factor=self.timeout_factor, image_size=int(self.image_size),
                    stored_image_size=int(self.run_config().perception.stored_image_size),
                    track_smooth_window=int(self.track_smooth_window), **self.execution_options())
        return RolloutConfig(**{**base, **fields})

    def seeds_of(self, method: str) -> int:
        """Training seeds 0..n-1 that `method` is run with."""
        return int(self.method_seeds.get(method, self.seeds))

    def methods_at(self, seed: int) -> list[str]:
        """The methods that run training seed `seed`."""
        return [m for m in self.methods if seed < self.seeds_of(m)]

    @property
    def starts_seed(self) -> int:
        if self.split not in ("dev", "test"):
            raise ValueError(f"split must be 'dev' or 'test', got {self.split!r}")
        return self.bench_seed if self.split == "dev" else self.test_seed

    def run_config(self) -> RunConfig:
        """The pipeline config of this bench (preset + overrides), built once per (preset, overrides, image_size,
        bench_version) and shared: callers read it, never change it. The memo sits outside the dataclass fields
        (asdict, BenchConfig(**asdict(cfg)) ignore it) and is rebuilt when one of those fields is changed."""
        version = {"chunk.measured_width": True} if self.bench_version != 4 else {}  # v5: q_t carries the width
        overrides = {"perception.policy_image_size": int(self.image_size), **version, **self.overrides}
        key = json.dumps([self.preset, overrides], sort_keys=True, default=str)
        memo = self.__dict__.get("_run_config_memo")
        if memo is None or memo[0] != key:
            memo = self.__dict__["_run_config_memo"] = (key, load_config(self.preset, overrides))
        return memo[1]

    def fingerprint(self, *, what: str, method: Optional[str] = None) -> str:
        """Cache key of a classifier or a policy result: the data (sizes, seed, per-demo stage versions), the
        stage's own version (code revision + config, pipeline.config.stage_version) and the bench settings the
        result depends on (not tasks/methods/seeds/rollouts)."""
        run = self.run_config()
        if what == "policy" and method in DERIVED_METHODS:  # evaluation-time methods reuse another row's policy
            return config_hash(self.fingerprint(what="policy", method=DERIVED_METHODS[method].policy_of), method,
                               S_STAR_FRACTION, per_demo_version(run))
        # Each bench version is its own data (its human demos).
        data = [self.robot_demos, self.human_demos, self.data_seed, SIM_VERSION, per_demo_version(run),
                stage_version("training_chunks", run),
                {"bench_version": self.bench_version, "human_version": self.human_version}]
        if what == "data":
            return config_hash(data)
        if what == "classifier":
            # The classifier's version hashes policy.diffusion too (pipeline.stages): the asset's code version.
            return config_hash(data, stage_version("kstar_classifier", run), stage_version("kstar_annotations", run))
        classifier = self.fingerprint(what="classifier") if METHOD_TABLE[method].needs_kstar else None
        if what == "training":  # the trained policy alone: no evaluation setting, so every split reuses it
            return config_hash(data, stage_version("policy", run, method), self.image_size, classifier)
        # How the image-state method is shown its images and how its track actions are lifted (its settings alone),
        # and the executor's options beyond v4's (the gripper hysteresis).
        execution = [self.track_smooth_window, IMAGE_ROLLOUT_REVISION] if state_kind(method) == "image" else []
        execution.append(self.execution_options())
        return config_hash(data, stage_version("policy", run, method), self.starts_seed, self.timeout_factor,
                           self.image_size, classifier, *execution)


def state_kind(method: str) -> str:
    if method in DERIVED_METHODS:
        return METHOD_TABLE[DERIVED_METHODS[method].policy_of].state_kind
    return METHOD_TABLE[method].state_kind


def _classifier(data: TaskData, chunks: ChunkSet, cfg: BenchConfig, seed: int, log) -> tuple[KStarResult, dict]:
    """k* of the task's human chunks and the report's classifier summary, cached per seed."""
    folder = data.folder / "classifier"
    fp = cfg.fingerprint(what="classifier")
    table, js = folder / f"kstar-seed{seed}-{fp}.parquet", folder / f"summary-seed{seed}-{fp}.json"
    if table.is_file() and js.is_file():
        summary = json.loads(js.read_text())
        Ledger(cfg.ledger_dir).put(data.task, f"classifier-seed{seed}-{fp}", summary)
        return KStarResult.from_frame(pd.read_parquet(table)), summary
    run = cfg.run_config()
    log(f"[{data.task}] classifier seed {seed} ({run.classifier.num_steps} steps)")
    t0 = time.time()
    can_validate = len(chunks.demos("robot")) >= 2 and len(chunks.demos("human")) >= 2
    clf = train_classifier(chunks, dataclasses.replace(run.classifier, seed=seed, progress=False), run.policy.diffusion,
                           evaluate=can_validate)
    ks = annotate_kstar(clf, chunks, dataclasses.replace(run.kstar, seed=seed))
    truth = np.array([data.demos[d]["feasible_true"] for d in ks.demo])
    demo_ids = sorted(set(ks.demo.tolist()))
    demo_k = np.array([ks.kstar[ks.demo == d].mean() for d in demo_ids])
    demo_infeasible = np.array([not data.demos[d]["feasible_true"] for d in demo_ids])
    summary = {
        "seconds": time.time() - t0,
        "usable_fraction": ks.usable_fraction.tolist(),
        "curve_feasible_mean": ks.curves[truth].mean(0).tolist() if truth.any() else None,
        "curve_infeasible_mean": ks.curves[~truth].mean(0).tolist() if (~truth).any() else None,
        "curve_feasible_q": np.percentile(ks.curves[truth], [25, 75], axis=0).tolist() if truth.any() else None,
        "curve_infeasible_q": np.percentile(ks.curves[~truth], [25, 75], axis=0).tolist() if (~truth).any() else None,
        "auroc_kstar_chunk": auroc(ks.kstar, ~truth),
        "auroc_kstar_demo": auroc(demo_k, demo_infeasible),
        **dict(zip(("auroc_kstar_demo_lo", "auroc_kstar_demo_hi"), auroc_interval(demo_k, demo_infeasible))),
        "median_kstar_feasible": float(np.median(ks.kstar[truth])) if truth.any() else None,
        "median_kstar_infeasible": float(np.median(ks.kstar[~truth])) if (~truth).any() else None,
        "never_fraction": float(np.mean(ks.kstar >= clf.diffusion.num_train_timesteps)),
        "val_accuracy_balanced": (clf.val_accuracy["balanced"].tolist() if clf.val_accuracy else None),
        "human_chunks": int(len(ks.kstar)), "human_chunks_feasible": int(truth.sum()),
    }
    folder.mkdir(parents=True, exist_ok=True)
    atomic.write_parquet(table, ks.to_frame())
    atomic.write_json(js, summary)
    Ledger(cfg.ledger_dir).put(data.task, f"classifier-seed{seed}-{fp}", summary)
    return ks, summary


def _train_cfg(cfg: BenchConfig, method: str, seed: int):
    tc = cfg.run_config().train_config(method, seed)
    tc.num_threads, tc.progress = int(cfg.num_threads), False
    return tc


def _strip(frames: list[np.ndarray], n: int = 6) -> np.ndarray:
    idx = np.linspace(0, len(frames) - 1, n).round().astype(int)
    small = [cv2.resize(frames[i], (frames[i].shape[1] // 2, frames[i].shape[0] // 2)) for i in idx]
    return np.concatenate(small, axis=1)


def _save_video(path: Path, frames: list[np.ndarray], fps: float = 5.0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()


def bench_starts(cfg: BenchConfig, task_name: str, distribution: str = "wide", task=None) -> list[dict]:
    """Start states 0..cfg.rollouts-1 of the bench's split (cfg.starts_seed): the same for every method."""
    task = task or get_task(task_name)
    return [initial_state(task_name, r, cfg.starts_seed, task, distribution) for r in range(cfg.rollouts)]


def evaluate_policy(policy, task_name: str, rig, folder: Path, cfg: BenchConfig, method: str, seed: int, *,
                    renderer=None, log=print, distribution: str = "wide", label: Optional[str] = None) -> dict:
    """Rollouts 0..cfg.rollouts-1 from the bench's seeded initial states, all in lockstep with one batched policy
    call per re-plan (outcomes equal the sequential `run_rollout`'s, tests/test_batched_rollouts.py); videos of
    the first cfg.videos rollouts of seed 0 under folder/videos."""
    task = get_task(task_name)
    rcfg = cfg.rollout_config()
    states = bench_starts(cfg, task_name, distribution, task)
    recorded = lambda r: seed == 0 and r < cfg.videos  # noqa: E731
    results = run_rollouts_batched(policy, task, rig, states, state_kind=state_kind(method), cfg=rcfg,
                                   record=recorded, renderer=renderer)
    outcomes, videos = [], []
    for r, res in enumerate(results):
        outcomes.append(res.to_dict())
        if recorded(r) and res.video_frames:
            vpath = Path(folder) / "videos" / f"{label or method}-seed{seed}-r{r:03d}.mp4"
            _save_video(vpath, res.video_frames)
            atomic.write_npz(Path(folder) / "videos" / f"{label or method}-seed{seed}-r{r:03d}-strip.npz",
                             strip=_strip(res.video_frames))
            videos.append(str(vpath))
    return {"outcomes": outcomes, "videos": videos}


def evaluate_stored_policies(policy_folder, methods, task_name: str, rig, folder: Path, cfg: BenchConfig,
                             log=print) -> tuple[dict, dict, dict]:
    """Roll out each method's stored policy artifact (`policy_folder(method)`): (results per method in the report's
    {"0": entry} form, success rate per method, method -> why skipped). A derived method (DemoDiffusion's SDEdit
    form) rolls out its base method's stored policy the way the bench does (pipeline.eval.sdedit)."""
    out, rates, skipped = {}, {}, {}
    for method in methods:
        base = DERIVED_METHODS[method].policy_of if method in DERIVED_METHODS else method
        trained, reason = policy_trained(policy_folder(base))
        if not trained:
            skipped[method] = reason if base == method else f"{base} (its policy): {reason}"
            continue
        policy = DiffusionPolicy.load(policy_folder(base))
        if method in DERIVED_METHODS:
            ev = {"outcomes": evaluate_sdedit(policy, task_name, rig, bench_starts(cfg, task_name), cfg, log=log),
                  "videos": [],
                  "policy_of": base}
        else:
            ev = evaluate_policy(policy, task_name, rig, folder, cfg, method, 0, log=log)
        successes = int(sum(o["success"] for o in ev["outcomes"]))
        out[method] = {"0": {"successes": successes, "rollouts": len(ev["outcomes"]), **ev}}
        rates[method] = successes / max(len(ev["outcomes"]), 1)
        log(f"{task_name} {method}: {successes}/{len(ev['outcomes'])}")
    return out, rates, skipped


def expert_ceiling(task_name: str, cfg: BenchConfig) -> dict:
    """The scripted robot expert from the exact evaluation starts: the success ceiling of the bench."""
    world = SimWorld(get_task(task_name))
    outcomes = []
    for r in range(cfg.rollouts):
        state = initial_state(task_name, r, cfg.starts_seed, world.task)
        log = run_robot_expert(world, state, np.random.default_rng([cfg.starts_seed, r]))
        outcomes.append({"rollout": r, "success": bool(log.success), "failure_mode": None if log.success else "expert"})
    return {"successes": int(sum(o["success"] for o in outcomes)), "rollouts": len(outcomes), "outcomes": outcomes}


def calibration_points(cfg: BenchConfig, data: TaskData, log=print) -> dict:
    """Expert on the evaluation starts (ceiling), robot-only (seed 0) on its own narrow starts, and an oracle
    Diffusion Policy trained on cfg.oracle_demos wide robot demos, evaluated on the evaluation starts; from bench v5
    on also `expert_replay` (the expert's logged actions through the bench's executor, pipeline.eval.expert_replay);
    cached. Each point holds its successes, rollouts and every rollout's outcome (`calibration_summary`)."""
    task = data.task
    key = _calibration_key(cfg)
    path = _calibration_path(cfg, task)
    if path.is_file():
        out = json.loads(path.read_text())
        Ledger(cfg.ledger_dir).put(task, key, out)
        return out
    out = {"expert": expert_ceiling(task, cfg)}
    log(f"[{task}] expert ceiling {out['expert']['successes']}/{cfg.rollouts}")
    robot = trained_policy(cfg, data, "robot_only", 0, log)[0]
    ev = evaluate_policy(robot, task, data.rig, data.folder, cfg, "robot_only", 1, log=log, distribution="narrow",
                         label="robot_only_narrow")
    out["robot_only_narrow"] = {"successes": int(sum(o["success"] for o in ev["outcomes"])), **ev}
    out["oracle"] = oracle_point(cfg, task, log)
    log(f"[{task}] robot-only narrow {out['robot_only_narrow']['successes']}/{cfg.rollouts}, "
        f"oracle {out['oracle']['successes']}/{cfg.rollouts}")
    if cfg.bench_version != 4:  # v5's zero-training point (v4 calibrations stay as they were computed)
        out["expert_replay"] = expert_replay_point(cfg, task)
        log(f"[{task}] expert replay through the executor {out['expert_replay']['successes']}/{cfg.rollouts}")
    atomic.write_json(path, out)
    Ledger(cfg.ledger_dir).put(task, key, _without_videos(out))
    return out


def expert_replay_point(cfg: BenchConfig, task: str) -> dict:
    """The zero-training calibration point (pipeline.eval.expert_replay): the expert's logged actions from the
    bench's starts, executed by the bench's own executor (cfg.rollout_config(): v5's hysteresis) in chunks of the
    policies' n_action_steps; with the executor's gripper thresholds it ran with."""
    rcfg = cfg.rollout_config()
    point = expert_replay(task, cfg.starts_seed, cfg.rollouts, cfg=rcfg,
                          n_action_steps=cfg.run_config().chunk.n_action_steps)
    return {**point, "gripper_close_above": rcfg.gripper_close_above, "gripper_open_below": rcfg.gripper_open_below}


ORACLE_JOB = "oracle"  # the job pool's name for the oracle's (data, training, rollouts) job


def oracle_point(cfg: BenchConfig, task: str, log=print) -> dict:
    """The oracle calibration point: a Diffusion Policy trained on cfg.oracle_demos wide robot demos, rolled out
    from the evaluation starts; cached on its own so the bench runs it as a pool job beside the methods."""
    path = _calibration_path(cfg, task, "oracle-")
    if path.is_file():
        return json.loads(path.read_text())
    data = _task_data(cfg, task, log)
    oracle_data = prepare_task_data(task, cfg.cache_root / "oracle", cfg.run_config(),
                                    robot_demos=cfg.oracle_demos, human_demos=0, seed=cfg.data_seed,
                                    workers=1 if mp_daemon() else cfg.workers, progress=cfg.progress, log=log,
                                    robot_distribution="wide", human_version=cfg.human_version)
    folder = oracle_data.folder / "policies" / \
        f"oracle-seed0-{config_hash(cfg.fingerprint(what='training', method='robot_only'), cfg.oracle_demos)}"

    def train():
        t0 = time.time()
        run = train_method(oracle_data.chunks("lowdim"), _train_cfg(cfg, "robot_only", 0))
        record_execution(run.policy, cfg.execution_options())
        return run, time.time() - t0

    oracle, info = _load_or_train(folder, train, f"[{task}] oracle", log)
    train_s, t1 = info["train_seconds"], time.time()
    ev = evaluate_policy(oracle, task, data.rig, data.folder, cfg, "robot_only", 1, log=log, label="oracle")
    out = {"successes": int(sum(o["success"] for o in ev["outcomes"])), **ev, "train_seconds": train_s,
           "eval_seconds": time.time() - t1}
    atomic.write_json(path, out)
    return out


def _calibration_path(cfg: BenchConfig, task: str, prefix: str = "") -> Path:
    """The calibration points' JSON in the local cache (prefix "oracle-": the oracle's part alone)."""
    return cfg.cache_root / task / "calibration" / f"{prefix}{_calibration_key(cfg)}.json"


def _calibration_key(cfg: BenchConfig) -> str:
    return f"calibration-{cfg.fingerprint(what='policy', method='robot_only')}-{cfg.rollouts}-{cfg.oracle_demos}"


def _without_videos(entry: dict) -> dict:
    """The ledger's copy: outcomes and figures only (videos stay in the local cache)."""
    if not isinstance(entry, dict):
        return entry
    return {k: _without_videos(v) for k, v in entry.items() if k != "videos"}


def _task_data(cfg: BenchConfig, task: str, log=print) -> TaskData:
    return prepare_task_data(task, cfg.cache_root, cfg.run_config(), robot_demos=cfg.robot_demos,
                             human_demos=cfg.human_demos, seed=cfg.data_seed, workers=cfg.workers,
                             progress=cfg.progress, log=log, human_version=cfg.human_version)


def _result_path(cfg: BenchConfig, task: str, method: str, seed: int) -> Path:
    """The job's result JSON in the local cache (the task's data folder is cfg.cache_root/<task>)."""
    return cfg.cache_root / task / "results" / f"{_job_key(cfg, method, seed)}.json"


def _job_key(cfg: BenchConfig, method: str, seed: int) -> str:
    return f"{method}-seed{seed}-{cfg.fingerprint(what='policy', method=method)}"


def _cached_entry(path: Path, cfg: BenchConfig, task: str = "", method: str = "", seed: int = 0
                  ) -> Optional[dict]:
    """A finished job from the local cache (path) or, failing that, from the committed ledger."""
    cached = json.loads(path.read_text()) if path.is_file() else None
    if not cached and task:
        cached = Ledger(cfg.ledger_dir).get(task, _job_key(cfg, method, seed))
        if cached:
            cached.setdefault("videos", [])
    if not cached or cached["rollouts"] < cfg.rollouts:
        return None
    entry = dict(cached)
    entry["outcomes"] = cached["outcomes"][:cfg.rollouts]
    entry["rollouts"] = cfg.rollouts
    entry["successes"] = int(sum(o["success"] for o in entry["outcomes"]))
    entry["cached"] = True
    return entry


RESUME_FILE = "resume.pt"  # a policy folder's partial checkpoint while its training runs (BenchConfig.checkpoint_every)


def train_job(cfg: BenchConfig, data: TaskData, method: str, seed: int, log=print, snapshot_steps=None,
              resume_dir: Optional[Path] = None):
    """(TrainResult, seconds): the method's chunks of the task (k* first where the method needs it) trained with
    the bench's TrainConfig for this seed; EMA snapshots at `snapshot_steps` (learning curves).

    resume_dir: the policy folder; with cfg.checkpoint_every the run saves a partial checkpoint there and, when
    one is there from a run that was stopped, continues from it (train_policy's resume: the same weights as an
    uninterrupted run). A curve (snapshot_steps) keeps its own partial checkpoint (curve_resume_file), which holds
    the snapshots taken so far; the curve removes it once its entry is written.
    seconds: this run's wall time plus the steps' wall time of the runs it resumed."""
    spec = METHOD_TABLE[method]
    kstar = _classifier(data, data.chunks("lowdim"), cfg, seed, log)[0] if spec.needs_kstar else None
    tc = _train_cfg(cfg, method, seed)
    partial = resume = None
    if resume_dir is not None and cfg.checkpoint_every > 0:
        name = curve_resume_file(snapshot_steps) if snapshot_steps else RESUME_FILE
        tc.checkpoint_every, partial = int(cfg.checkpoint_every), Path(resume_dir) / name
        resume = _usable_partial_checkpoint(partial, f"[{data.task}] {method} seed {seed}", log)

    started = [time.time()]

    def announce(chunks: ChunkSet) -> None:  # the chunks are ready: training starts (the clock, as before)
        log(f"[{data.task}] train {method} seed {seed} ({tc.num_steps} steps, {len(chunks)} chunks"
            + (f", snapshots at {list(snapshot_steps)})" if snapshot_steps else ")"))
        started[0] = time.time()

    # The store path the policy assets take, on the bench's in-memory fan-in, its per-seed k* and its rig.
    trained = train_from_store(data.store, cfg.run_config(), method, data.task, train_cfg=tc,
                               chunks=data.chunks("keypoints" if spec.state_kind == "keypoints" else "lowdim"),
                               feasible=data.feasible, kstar=kstar, rig=data.rig, image_size=int(cfg.image_size),
                               on_chunks=announce, snapshot_steps=snapshot_steps or (), checkpoint_path=partial,
                               resume_from=resume)
    if trained.result is None:
        raise DataError(f"{method}: {trained.reason}", path=str(data.store.root), field="observations",
                        demo=next(iter(trained.demos_without_images or {}), None))
    run = trained.result
    record_execution(run.policy, cfg.execution_options())  # the server and the viewer then execute it alike
    return run, time.time() - started[0] + run.seconds_before_resume


def curve_resume_file(snapshot_steps) -> str:
    """A learning curve's partial checkpoint in the policy folder: one per set of snapshot steps."""
    return f"resume-curve-{config_hash(sorted(int(k) for k in snapshot_steps))}.pt"


def _usable_partial_checkpoint(path: Path, label: str, log=print) -> Optional[Path]:
    """The partial checkpoint to resume from, or None (none there, or unreadable: then it is removed)."""
    if not path.is_file():
        return None
    try:
        step = int(load_checkpoint(path)["step"])
    except DataError as exc:
        log(f"{label}: partial checkpoint {path} unusable ({exc}); training from step 0")
        remove_partial_checkpoint(path)
        return None
    log(f"{label}: resuming from the partial checkpoint at step {step}")
    return path


def remove_partial_checkpoint(path: Path) -> None:
    for p in (path, checkpoint_sidecar(path)):
        p.unlink(missing_ok=True)


def policy_folder(cfg: BenchConfig, data: TaskData, method: str, seed: int) -> Path:
    """Where the bench keeps a trained (task, method, seed) policy: keyed by what training reads only, so the
    dev and test splits (and a rerun with more rollouts) evaluate one checkpoint."""
    return data.folder / "policies" / f"{method}-seed{seed}-{cfg.fingerprint(what='training', method=method)}"


def trained_policy(cfg: BenchConfig, data: TaskData, method: str, seed: int, log=print):
    """(policy, metrics): the saved checkpoint of (task, method, seed) when there is one, else trained and saved.
    metrics: train_seconds, final_loss, counted_fraction of the training that made it, and reused."""
    folder = policy_folder(cfg, data, method, seed)
    return _load_or_train(folder, lambda: train_job(cfg, data, method, seed, log, resume_dir=folder),
                          f"[{data.task}] {method} seed {seed}", log)


def _load_or_train(folder: Path, train: Callable, label: str, log=print):
    """(policy, metrics) from the checkpoint folder if it holds one, else from train() -> (TrainResult, seconds),
    saved there with its metrics (train_seconds, final_loss, counted_fraction) for the next reuse."""
    if has_saved_policy(folder):
        policy = DiffusionPolicy.load(folder)
        log(f"{label}: trained policy reused from {folder.name}")
        return policy, {**(policy.artifact_config.get("metrics") or {}), "reused": True}
    run, train_s = train()
    return run.policy, {**save_trained_policy(folder, run, train_s), "reused": False}


def has_saved_policy(folder: Path) -> bool:
    """Whether a checkpoint folder holds a saved policy (what _load_or_train reuses)."""
    return (folder / "model.pt").is_file() and (folder / "config.json").is_file()


def save_trained_policy(folder: Path, run, train_s: float) -> dict:
    """Save a finished training run's policy in its checkpoint folder with its metrics (train_seconds,
    final_loss, counted_fraction), which a later _load_or_train returns; the metrics."""
    metrics = {"train_seconds": train_s,
               "final_loss": {k: float(np.mean(v[-50:])) for k, v in run.losses.items() if v},
               "counted_fraction": run.counted_fraction}
    run.policy.save(folder, metrics=metrics)
    remove_partial_checkpoint(Path(folder) / RESUME_FILE)
    return metrics


def train_and_evaluate(cfg: BenchConfig, task: str, method: str, seed: int, log=print) -> dict:
    """One (task, method, seed): train (k* first for xdiffusion), roll out, cache the result JSON."""
    torch.set_num_threads(max(1, int(cfg.num_threads)))
    out_path = _result_path(cfg, task, method, seed)
    cached = _cached_entry(out_path, cfg, task, method, seed)
    if cached:
        return cached
    data = _task_data(cfg, task, log)
    if method in DERIVED_METHODS:
        return _evaluate_derived(cfg, data, method, seed, out_path, log)
    fp = cfg.fingerprint(what="policy", method=method)
    policy, trained = trained_policy(cfg, data, method, seed, log)
    t1 = time.time()
    ev = evaluate_policy(policy, task, data.rig, data.folder, cfg, method, seed, log=log)
    train_s = trained["train_seconds"]
    entry = {"task": task, "method": method, "seed": seed, "rollouts": cfg.rollouts,
             "successes": int(sum(o["success"] for o in ev["outcomes"])),
             "outcomes": ev["outcomes"], "videos": ev["videos"],
             "train_seconds": train_s, "eval_seconds": time.time() - t1,
             "final_loss": trained["final_loss"], "counted_fraction": trained["counted_fraction"],
             "policy_reused": trained["reused"], "fingerprint": fp}
    atomic.write_json(out_path, entry)
    Ledger(cfg.ledger_dir).put(task, _job_key(cfg, method, seed), _without_videos(entry))
    log(f"[{task}] {method} seed {seed}: {entry['successes']}/{cfg.rollouts} "
        f"(train {train_s:.0f} s, eval {entry['eval_seconds']:.0f} s)")
    return entry


def _evaluate_derived(cfg: BenchConfig, data: TaskData, method: str, seed: int, out_path: Path, log) -> dict:
    """DemoDiffusion (SDEdit form): the base row's policy of the same seed (trained here if not cached) denoises
    each start's own retargeted human demo from s* (pipeline.eval.sdedit)."""
    task = data.task
    base = DERIVED_METHODS[method].policy_of
    policy = trained_policy(cfg, data, base, seed, log)[0]
    t1 = time.time()
    outcomes = evaluate_sdedit(policy, task, data.rig, bench_starts(cfg, task), cfg, log=log)
    entry = {"task": task, "method": method, "seed": seed, "rollouts": cfg.rollouts,
             "successes": int(sum(o["success"] for o in outcomes)), "outcomes": outcomes, "videos": [],
             "train_seconds": 0.0, "eval_seconds": time.time() - t1, "final_loss": {}, "counted_fraction": {},
             "policy_of": base, "fingerprint": cfg.fingerprint(what="policy", method=method)}
    atomic.write_json(out_path, entry)
    Ledger(cfg.ledger_dir).put(task, _job_key(cfg, method, seed), _without_videos(entry))
    log(f"[{task}] {method} seed {seed}: {entry['successes']}/{cfg.rollouts} (eval {entry['eval_seconds']:.0f} s)")
    return entry


def _job(args: tuple) -> tuple[str, str, int, dict]:
    cfg_dict, task, method, seed = args
    cfg = BenchConfig(**cfg_dict)
    return task, method, seed, _run_job(cfg, task, method, seed, log=lambda m: print(m, flush=True))


def _run_job(cfg: BenchConfig, task: str, method: str, seed: int, log) -> dict:
    """One entry of the job list: the oracle calibration point or a (task, method, seed) job."""
    if method == ORACLE_JOB:
        return oracle_point(cfg, task, log)
    return train_and_evaluate(cfg, task, method, seed, log=log)


def _data_summary(data: TaskData) -> dict:
    humans = [d for d, v in data.demos.items() if v["embodiment"] == "human"]
    return {"robot_demos": sum(v["embodiment"] == "robot" for v in data.demos.values()),
            "human_demos": len(humans),
            "human_demos_trained": len(data.chunks("lowdim").demos("human")),
            "human_feasible_true": int(sum(data.demos[d]["feasible_true"] for d in humans)),
            "human_feasible_pred": int(sum(data.feasible.values())),
            "excluded": dict(data.excluded),
            "replay_agreement": float(np.mean([data.demos[d]["feasible_true"] == data.demos[d]["feasible_pred"]
                                               for d in humans])) if humans else None}


def run_paper_bench(cfg: BenchConfig, *, command: str = "", log: Callable[[str], None] = print) -> dict:
    """Train and evaluate every (task, method, seed); finished jobs are reused (resume) from the local cache or
    the committed ledger (cfg.ledger_dir). A task whose jobs, classifier summaries, calibration points and data
    summary are all in the ledger is reported without generating its data.

    cfg.jobs > 1 runs that many (task, method, seed) jobs in parallel processes (each with
    cfg.num_threads torch threads); results are the same as sequentially: every job is seeded.
    """
    t_start = time.time()
    torch.set_num_threads(max(1, int(cfg.num_threads)))
    ledger = Ledger(cfg.ledger_dir)
    results: dict = {"command": command or " ".join(sys.argv), "revision": git_revision(),
                     "config": asdict(cfg), "tasks": {}, "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    datas: dict[str, TaskData] = {}

    def data_of(task: str) -> TaskData:
        if task not in datas:
            datas[task] = _task_data(cfg, task, log)
            ledger.put(task, f"data-{cfg.fingerprint(what='data')}", _data_summary(datas[task]))
        return datas[task]

    clf_fp = cfg.fingerprint(what="classifier")
    todo, entries = [], {}
    for task in cfg.tasks:
        for seed in range(cfg.seeds):
            for method in cfg.methods_at(seed):
                cached = _cached_entry(_result_path(cfg, task, method, seed), cfg, task, method, seed)
                if cached:
                    entries[(task, method, seed)] = cached
                    log(f"[{task}] {method} seed {seed}: cached {cached['successes']}/{cached['rollouts']}")
                else:
                    todo.append((task, method, seed))
    # Classifiers first (xdiffusion needs k*; the report needs every seed's summary), in this process.
    summaries: dict = {}
    for task in cfg.tasks:
        kstar_methods = [m for m in cfg.methods if METHOD_TABLE[m].needs_kstar]
        if kstar_methods:
            for seed in range(max(cfg.seeds_of(m) for m in kstar_methods)):
                summary = ledger.get(task, f"classifier-seed{seed}-{clf_fp}")
                needs_table = any(j[0] == task and j[1] in kstar_methods and j[2] == seed for j in todo)
                if summary is None or needs_table:
                    summary = _classifier(data_of(task), data_of(task).chunks("lowdim"), cfg, seed, log)[1]
                summaries[(task, seed)] = summary
    for task in dict.fromkeys(j[0] for j in todo):  # every job's data, once, here: pool jobs only read it
        data_of(task)
    t_data = time.time() - t_start
    # The oracle (its own data, a training run and rollouts) is a pool job too, so it runs beside the methods.
    if cfg.calibration:
        todo += [(task, ORACLE_JOB, 0) for task in cfg.tasks if ledger.get(task, _calibration_key(cfg)) is None
                 and not _calibration_path(cfg, task).is_file()]
    # Slow jobs first so the pool's tail is short.
    cost = {"motiontracks": 4, "demodiffusion": 2, ORACLE_JOB: 1.5}
    todo.sort(key=lambda j: -cost.get(j[1], 1))
    bar = tqdm(total=len(todo), desc="bench jobs", disable=not cfg.progress)
    if int(cfg.jobs) > 1 and len(todo) > 1:
        cfg_dict = asdict(cfg)
        cfg_dict["progress"] = False
        with mp.get_context("spawn").Pool(min(int(cfg.jobs), len(todo))) as pool:
            for task, method, seed, entry in pool.imap_unordered(_job, [(cfg_dict, *j) for j in todo]):
                entries[(task, method, seed)] = entry
                bar.update()
    else:
        for task, method, seed in todo:
            entries[(task, method, seed)] = _run_job(cfg, task, method, seed, log)
            bar.update()
    bar.close()
    for task in cfg.tasks:
        data_summary = ledger.get(task, f"data-{cfg.fingerprint(what='data')}")
        if data_summary is None:
            data_summary = _data_summary(data_of(task))
        task_out = {"data": data_summary, "methods": {}, "classifier": {}}
        for seed in range(cfg.seeds):
            for method in cfg.methods_at(seed):
                task_out["methods"].setdefault(method, {})[str(seed)] = entries[(task, method, seed)]
            if (task, seed) in summaries:
                task_out["classifier"][str(seed)] = summaries[(task, seed)]
        task_out["seconds"] = sum(e.get("train_seconds", 0) + e.get("eval_seconds", 0)
                                  for m in task_out["methods"].values() for e in m.values() if not e.get("cached"))
        if cfg.calibration:
            calib = ledger.get(task, _calibration_key(cfg))
            task_out["calibration"] = calib if calib is not None else calibration_points(cfg, data_of(task), log)
        results["tasks"][task] = task_out
    results["data_seconds"] = t_data
    results["wall_seconds"] = time.time() - t_start
    return results
