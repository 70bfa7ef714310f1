"""One training entry point for every method, plus checkpoints (save, load, resume).

Methods (TrainConfig.method):
  robot_only     robot chunks only (Diffusion Policy).
  naive          robot + all human chunks, every k.
  filtered       robot + human chunks of `feasible_demos`, every k.
  xdiffusion     robot + all human chunks; a human sample counts only where k >= k*(chunk).
  xdiffusion_replay  xdiffusion with the feasibility replay as a k* prior: human chunks of `feasible_demos`
                 count at every k (k* = 0), the others where k >= k*(chunk).
  demodiffusion  two denoisers with one shared normalizer: "human" (human chunks) and "robot"
                 (robot chunks); the policy runs "human" for the first 60% of reverse steps.
  pointpolicy    naive on a keypoint state (chunks built with ChunkConfig(state_kind="keypoints")).
  motiontracks   naive on an image state; needs a registered image encoder (segmentation stage).

Masked loss (xdiffusion): per-sample MSE l_i over (H, D); weight w_i = 1 for robot samples and
for human samples with k_i >= k*_i, else 0; loss = sum(w_i l_i) / max(sum(w_i), 1), the mean over
counted samples (see docs/learning.md for why). By default batches are drawn from the counted
(sample, k) pairs only (TrainConfig.kstar_sampling), so every draw counts.
"""

from __future__ import annotations

import copy
import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional

import numpy as np
import torch
from tqdm.auto import tqdm

from pipeline.errors import DataError
from pipeline.io import atomic
from pipeline.learning import encoders
from pipeline.learning.learning_config import TrainConfig, from_json, to_dict, to_json
from pipeline.learning.data import ChunkSet
from pipeline.learning.ema import EMA
from pipeline.learning.methods import METHOD_TABLE
from pipeline.learning.noise import make_train_scheduler, noise_chunks
from pipeline.learning.normalizer import ChunkNormalizer
from pipeline.learning.policy import DenoiserNet, DiffusionPolicy
from pipeline.learning.torchrun_job import read_result_parts, run_local, write_job

CHECKPOINT_FORMAT = "xdiff-policy-1"


@dataclass
class _Stage:
    """One denoiser being trained: its samples (normalized) and optional per-sample k*."""
    name: str
    obs: torch.Tensor
    actions: torch.Tensor
    kstar: Optional[torch.Tensor]  # (N,) long; None: every sample counts at every k
    is_robot: torch.Tensor  # (N,) bool
    net: DenoiserNet
    ema: EMA
    optimizer: torch.optim.Optimizer
    sampler: Optional["_BatchSampler"] = None  # built on first draw from the fields above


@dataclass
class _BatchSampler:
    """The per-stage tensors `_draw_samples` needs, computed once (index lists, human k*, pair weights)."""
    key: tuple  # (kstar, is_robot) held by reference, then the config values they were built for
    robot: torch.Tensor
    human: torch.Tensor
    h_kstar: Optional[torch.Tensor]
    pooled_weights: Optional[torch.Tensor]  # valid-pair weights over all samples (None: uniform draws)
    human_weights: Optional[torch.Tensor]  # the same over the human samples
    no_human_pair: bool  # valid_pairs and every human chunk has k* = K: robot-only batches


def _sampler_for(stage: _Stage, cfg: TrainConfig, K: int) -> _BatchSampler:
    key = (stage.kstar, stage.is_robot, stage.actions.shape[0], cfg.kstar_sampling, cfg.robot_fraction, K)
    old = stage.sampler
    if old is not None and all(a is b if isinstance(a, torch.Tensor) or a is None else a == b
                               for a, b in zip(old.key, key)):
        return old
    robot = torch.nonzero(stage.is_robot).flatten()
    human = torch.nonzero(~stage.is_robot).flatten()
    h_kstar = None if stage.kstar is None else stage.kstar[human]
    pairs = stage.kstar is not None and cfg.kstar_sampling == "valid_pairs"
    pooled = _valid_pair_counts(stage.kstar, K).double() if pairs else None
    human_w = _valid_pair_counts(h_kstar, K).double() if pairs else None
    stage.sampler = _BatchSampler(key, robot, human, h_kstar, pooled, human_w,
                                  pairs and int(human_w.sum()) == 0)
    return stage.sampler


@dataclass
class TrainResult:
    policy: DiffusionPolicy
    losses: dict[str, list[float]]  # per stage, one value per step
    steps: int
    checkpoint: Optional[Path] = None
    # xdiffusion: share of (sample, k) pairs the loss counts (masked: of the draws; valid_pairs: of all pairs)
    counted_fraction: dict[str, float] = field(default_factory=dict)
    step_seconds: list[float] = field(default_factory=list)  # wall time of each step of this run
    step_cpu_seconds: list[float] = field(default_factory=list)  # CPU time (all threads) of each step of this run
    # step -> the EMA policy as it was after that many steps (train_policy's snapshot_steps), for learning curves
    snapshots: dict[int, DiffusionPolicy] = field(default_factory=dict)
    seconds_before_resume: float = 0.0  # the steps' wall time of the runs that wrote resume_from


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up, then cosine decay to 0 at num_steps."""
    warm = cfg.optim.warmup_steps
    if step < warm:
        return cfg.optim.lr * (step + 1) / warm
    span = max(cfg.num_steps - warm, 1)
    return cfg.optim.lr * 0.5 * (1.0 + math.cos(math.pi * min(step - warm, span) / span))


def masked_denoising_loss(pred: torch.Tensor, target: torch.Tensor, k: torch.Tensor,
                          kstar: Optional[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean over counted samples of the per-sample MSE. Returns (loss, counted mask)."""
    per_sample = (pred - target).square().mean(dim=(1, 2))
    if kstar is None:
        return per_sample.mean(), torch.ones_like(per_sample, dtype=torch.bool)
    counted = k >= kstar
    weights = counted.to(per_sample.dtype)
    return (per_sample * weights).sum() / weights.sum().clamp_min(1.0), counted


def _valid_pair_counts(kstar: torch.Tensor, K: int) -> torch.Tensor:
    """Per sample, how many k in [0, K) satisfy k >= k*."""
    return (K - kstar).clamp_min(0)


def _draw_from(n: int, kstar: Optional[torch.Tensor], cfg: TrainConfig, K: int, batch: int,
               generator: torch.Generator, weights: Optional[torch.Tensor] = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """`batch` (sample index in [0, n), k) draws: uniform over samples and k, or, with k* and
    kstar_sampling="valid_pairs", uniform over the (sample, k) pairs with k >= k* (sample i drawn with weight
    K - k*_i, then k uniform in [k*_i, K)): the distribution the masked mean sees after masking, without the
    draws it throws away. weights: those K - k*_i, precomputed (else computed here)."""
    if kstar is None or cfg.kstar_sampling == "masked":
        return torch.randint(n, (batch,), generator=generator), torch.randint(K, (batch,), generator=generator)
    if weights is None:
        weights = _valid_pair_counts(kstar, K).double()
    if float(weights.sum()) <= 0:
        raise DataError("no (chunk, k) pair is usable: every chunk has k* = K", field="kstar")
    idx = torch.multinomial(weights, batch, replacement=True, generator=generator)
    low = kstar[idx]
    u = torch.rand(batch, generator=generator, dtype=torch.float64)
    return idx, (low + (u * (K - low)).long()).clamp_max(K - 1)


def _draw_samples(stage: _Stage, cfg: TrainConfig, K: int, generator: torch.Generator
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """(sample indices, diffusion steps) of one batch. With cfg.robot_fraction and both embodiments in the
    stage, that share of the batch comes from the robot samples (every k) and the rest from the human ones
    (X-Diffusion: from their valid (chunk, k >= k*) pairs); else from the pooled samples. Whole-batch tensor
    ops only; the index lists and pair weights are computed once per stage (`_sampler_for`)."""
    n, batch = stage.actions.shape[0], cfg.batch_size
    sm = _sampler_for(stage, cfg, K)
    robot, human = sm.robot, sm.human
    if cfg.robot_fraction is None or len(robot) == 0 or len(human) == 0:
        return _draw_from(n, stage.kstar, cfg, K, batch, generator, sm.pooled_weights)
    if sm.no_human_pair:
        r_idx, r_k = _draw_from(len(robot), None, cfg, K, batch, generator)  # no human pair is usable
        return robot[r_idx], r_k
    n_robot = min(max(int(round(batch * cfg.robot_fraction)), 1), batch - 1)
    r_idx, r_k = _draw_from(len(robot), None, cfg, K, n_robot, generator)
    h_idx, h_k = _draw_from(len(human), sm.h_kstar, cfg, K, batch - n_robot, generator, sm.human_weights)
    return torch.cat([robot[r_idx], human[h_idx]]), torch.cat([r_k, h_k])


def _select_training_chunks(chunks: ChunkSet, cfg: TrainConfig, kstar, feasible_demos
                            ) -> dict[str, tuple[ChunkSet, Optional[torch.Tensor]]]:
    """Method -> {stage name: (chunks, k* or None)}."""
    method, K = cfg.method, cfg.diffusion.num_train_timesteps
    robot, human = chunks.robot(), chunks.human()
    if len(robot) == 0:
        raise DataError("no robot chunks in the training data", field="embodiment")
    if method == "robot_only":
        return {"policy": (robot, None)}
    spec = METHOD_TABLE.get(method)
    if (method in ("naive", "pointpolicy", "motiontracks", "demodiffusion") or (spec and spec.needs_kstar)) \
            and len(human) == 0:
        raise DataError(f"method {method} needs human chunks", field="embodiment")
    if method == "pointpolicy" and not any(c.startswith("kp_") for c in chunks.state_columns):
        raise DataError("pointpolicy needs a keypoint state: build chunks with ChunkConfig(state_kind='keypoints')",
                        field="state_kind")
    if method == "motiontracks":
        if cfg.encoder.name not in encoders.IMAGE_ENCODERS:
            raise ValueError(f"motiontracks needs an image encoder ({sorted(encoders.IMAGE_ENCODERS)}); "
                             f"got {cfg.encoder.name!r}")
        if len(chunks.obs_shape) != 3:
            raise DataError(f"motiontracks needs image observations (C, H, W); got {chunks.obs_shape}", field="obs")
    if method in ("naive", "pointpolicy", "motiontracks"):
        return {"policy": (chunks, None)}
    if method == "filtered":
        if feasible_demos is None:
            raise ValueError("filtered needs feasible_demos (the human demo ids the feasibility replay kept)")
        keep = chunks.is_robot.numpy() | _feasible_human(chunks, human, feasible_demos)
        mix = chunks.subset(keep)
        return {"policy": (mix, None)}
    if spec is not None and spec.needs_kstar:
        if kstar is None:
            raise ValueError(f"{method} needs kstar: one value per chunk (robot chunks are ignored)")
        ks = torch.as_tensor(np.asarray(kstar), dtype=torch.long).flatten()
        if ks.numel() != len(chunks):
            raise DataError(f"kstar has {ks.numel()} values for {len(chunks)} chunks", field="kstar")
        if (ks < 0).any() or (ks > K).any():
            raise DataError(f"kstar must lie in [0, {K}]", field="kstar")
        ks = torch.where(chunks.is_robot, torch.zeros_like(ks), ks)  # robot samples always count
        if spec.kstar_prior == "replay":  # the replay's feasible demos: every k; the rest keep the classifier's k*
            if feasible_demos is None:
                raise ValueError(f"{method} needs feasible_demos (the human demo ids the feasibility replay kept)")
            ks = torch.where(torch.as_tensor(_feasible_human(chunks, human, feasible_demos)), torch.zeros_like(ks), ks)
        if cfg.kstar_by_feasibility:
            if feasible_demos is None:
                raise ValueError(f"kstar_by_feasibility={cfg.kstar_by_feasibility!r} needs feasible_demos")
            feasible = torch.as_tensor(_feasible_human(chunks, human, feasible_demos))
            if cfg.kstar_by_feasibility == "drop_infeasible":
                ks = torch.where(~chunks.is_robot & ~feasible, torch.full_like(ks, K), ks)
            else:
                ks = torch.where(feasible, torch.zeros_like(ks), ks)
        return {"policy": (chunks, ks)}
    if method == "demodiffusion":
        return {"human": (human, None), "robot": (robot, None)}
    raise ValueError(f"unknown method {method!r}")


def _feasible_human(chunks: ChunkSet, human: ChunkSet, feasible_demos) -> np.ndarray:
    """Per chunk: does it belong to one of the feasible human demos (every id must be a human demo of the data)."""
    feasible = set(map(str, feasible_demos))
    unknown = sorted(feasible - set(human.demos()))
    if unknown:
        raise DataError("feasible demo is not a human demo of the training data", demo=unknown[0],
                        field="feasible_demos")
    return np.isin(chunks.demo, np.asarray(sorted(feasible), dtype=object))


def _checkpoint_payload(cfg: TrainConfig, stages: list[_Stage], normalizer: ChunkNormalizer, chunks: ChunkSet,
                        step: int, generator: torch.Generator, losses: dict[str, list[float]],
                        train_seconds: float = 0.0, snapshots: Optional[dict] = None) -> dict:
    return {
        "format": CHECKPOINT_FORMAT,
        "config_json": to_json(cfg),
        "obs_shape": torch.tensor(chunks.obs_shape, dtype=torch.long),
        "action_dim": chunks.action_dim,
        "state_columns": list(chunks.state_columns),
        "action_columns": list(chunks.action_columns),
        "normalizer": normalizer.state_dict(),
        "models": {s.name: s.net.state_dict() for s in stages},
        "ema": {s.name: s.ema.state_dict() for s in stages},
        "optimizers": {s.name: s.optimizer.state_dict() for s in stages},
        "step": step,
        "rng": generator.get_state(),
        "losses": {name: torch.tensor(v, dtype=torch.float32) for name, v in losses.items()},
        "train_seconds": float(train_seconds),  # the steps' wall time so far, over every resumed run
        # the learning-curve snapshots taken so far (step -> stage -> EMA weights), so a curve resumes too
        "snapshots": {int(k): {name: net.state_dict() for name, net in p.nets.items()}
                      for k, p in (snapshots or {}).items()},
    }


def save_checkpoint(path, payload: dict) -> Path:
    """torch.save of plain tensors/dicts (atomic), plus a readable <path>.json with the config."""
    path = Path(path)
    with atomic.atomic_path(path) as tmp:
        torch.save(payload, tmp)
    atomic.write_json(checkpoint_sidecar(path),
                      {"format": payload["format"], "step": payload["step"],
                       "config": to_dict(from_json(TrainConfig, payload["config_json"]))})
    return path


def checkpoint_sidecar(path) -> Path:
    """The readable <path>.json that save_checkpoint writes beside a checkpoint."""
    path = Path(path)
    return path.with_suffix(path.suffix + ".json")


def load_checkpoint(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise DataError("checkpoint is missing", path=path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise DataError(f"cannot load checkpoint: {exc}", path=path) from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise DataError(f"not a {CHECKPOINT_FORMAT} checkpoint", path=path, field="format")
    return payload


def load_policy(path, *, use_ema: bool = True) -> DiffusionPolicy:
    """Inference policy from a checkpoint (EMA weights by default)."""
    payload = load_checkpoint(path)
    cfg = from_json(TrainConfig, payload["config_json"])
    obs_shape = tuple(int(v) for v in payload["obs_shape"].tolist())
    nets = {}
    for name, state in payload["models"].items():
        net = DenoiserNet(obs_shape, int(payload["action_dim"]), cfg)
        net.load_state_dict(payload["ema"][name]["model"] if use_ema else state)
        nets[name] = net
    return DiffusionPolicy(nets, ChunkNormalizer.from_state_dict(payload["normalizer"]), cfg, obs_shape,
                           state_columns=payload["state_columns"], action_columns=payload["action_columns"])


def build_stages(chunks: ChunkSet, cfg: TrainConfig, kstar=None, feasible_demos=None
                 ) -> tuple[list[_Stage], ChunkNormalizer, torch.Generator]:
    """The denoisers of `cfg.method` with their normalized samples, the normalizer and the seeded generator, in the
    one order that makes runs repeatable (train_policy and every rank of the torchrun path build them here)."""
    stage_data = _select_training_chunks(chunks, cfg, kstar, feasible_demos)
    # One normalizer rule for every method: fitted on all of the task's chunks (both embodiments), so no method's
    # outputs are clipped to the box of the data it happens to train on (DDIM clips x0 to [-1, 1]).
    normalizer = ChunkNormalizer.fit(chunks.obs, chunks.actions, lowdim_obs=len(chunks.obs_shape) == 1)
    torch.manual_seed(cfg.seed)
    generator = torch.Generator().manual_seed(cfg.seed)
    stages: list[_Stage] = []
    for name, (part, ks) in stage_data.items():
        net = DenoiserNet(chunks.obs_shape, chunks.action_dim, cfg)
        opt = torch.optim.AdamW(net.parameters(), lr=cfg.optim.lr, betas=tuple(cfg.optim.betas),
                                weight_decay=cfg.optim.weight_decay, fused=True)
        stages.append(_Stage(name, normalizer.normalize_obs(part.obs), normalizer.action.normalize(part.actions),
                             ks, part.is_robot.clone(), net,
                             EMA(net, power=cfg.optim.ema_power, max_decay=cfg.optim.ema_max_decay), opt))
    return stages, normalizer, generator


def train_step(s: _Stage, cfg: TrainConfig, scheduler, lr: float, generator: torch.Generator
               ) -> tuple[float, torch.Tensor]:
    """One optimizer step of one stage: draw a batch (indices into the stage's normalized tensors), noise it,
    masked denoising loss, backward, clip, fused AdamW, foreach EMA. Returns (loss, counted mask)."""
    K = cfg.diffusion.num_train_timesteps
    idx, k = _draw_samples(s, cfg, K, generator)
    clean = s.actions[idx]
    eps = torch.randn(clean.shape, generator=generator)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.precision == "bf16"):
        pred = s.net(noise_chunks(scheduler, clean, k, eps), k, s.obs[idx])
    pred = pred.float()
    loss, counted = masked_denoising_loss(pred, eps, k, None if s.kstar is None else s.kstar[idx])
    for group in s.optimizer.param_groups:
        group["lr"] = lr
    s.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(s.net.parameters(), cfg.optim.grad_clip_norm, foreach=True)
    s.optimizer.step()
    s.ema.update(s.net)
    return float(loss.detach()), counted


def method_training_inputs(chunks: ChunkSet, cfg: TrainConfig, *, kstar=None, feasible: Optional[dict] = None
                           ) -> tuple[Optional[np.ndarray], Optional[list[str]]]:
    """The method table's reading of k* and the feasibility verdicts for `cfg.method`: (k* per chunk or None,
    the feasible human demo ids or None). k* for methods with needs_kstar (xdiffusion_replay's replay prior
    included); feasible demos for methods that filter on them or take them as a k* prior, and for k* methods
    with cfg.kstar_by_feasibility. The one selection of train_method, on one process or many."""
    spec = METHOD_TABLE[cfg.method]
    if spec.needs_kstar and kstar is None:
        raise ValueError(f"{cfg.method} needs k* (a KStarResult from annotate_kstar)")
    human = set(chunks.demos("human"))
    ks = kstar.kstar_for(chunks) if spec.needs_kstar else None
    demos = sorted(d for d, ok in (feasible or {}).items() if ok and d in human) \
        if spec.needs_feasible or (spec.needs_kstar and cfg.kstar_by_feasibility) else None
    return ks, demos


def train_method(chunks: ChunkSet, cfg: TrainConfig, *, kstar=None, feasible: Optional[dict] = None,
                 snapshot_steps: Iterable[int] = (), checkpoint_path=None, resume_from=None, nproc: int = 1,
                 job_dir=None, timeout: Optional[float] = None, env: Optional[dict] = None,
                 progress: Optional[Callable[[int, int], None]] = None) -> TrainResult:
    """Train one method of the method table from a task's chunks: the one entry from chunks and k* to a trained
    artifact (the `policy_<method>` assets, the bench and `xdiff train` reach it through
    store_training.train_from_store). kstar: a KStarResult (needed by methods with needs_kstar); feasible: human
    demo -> the feasibility replay's verdict; snapshot_steps, checkpoint_path, resume_from: see train_policy.

    nproc > 1: the same selection (method_training_inputs), then `nproc` local torchrun processes
    (train_policy_ddp; job_dir, timeout, env: its own); the result matches nproc == 1 up to float summation
    order. Snapshots and `progress` (train_policy's) are single-process features."""
    ks, demos = method_training_inputs(chunks, cfg, kstar=kstar, feasible=feasible)
    if nproc == 1:
        return train_policy(chunks, cfg, kstar=ks, feasible_demos=demos, snapshot_steps=snapshot_steps,
                            checkpoint_path=checkpoint_path, resume_from=resume_from, progress=progress)
    if tuple(snapshot_steps):
        raise ValueError("snapshot_steps needs nproc == 1 (the torchrun path keeps no learning-curve snapshots)")
    return train_policy_ddp(chunks, cfg, nproc, kstar=ks, feasible_demos=demos, checkpoint_path=checkpoint_path,
                            resume_from=resume_from, job_dir=job_dir, timeout=timeout, env=env)


def train_policy_ddp(chunks: ChunkSet, cfg: TrainConfig, nproc: int, *, kstar=None,
                     feasible_demos: Optional[Iterable[str]] = None, checkpoint_path=None, resume_from=None,
                     job_dir=None, timeout: Optional[float] = None, env: Optional[dict] = None) -> TrainResult:
    """train_policy on `nproc` local processes (torchrun, gloo on CPU / nccl on GPUs); same arguments and result.

    The global batch is cfg.batch_size, split across the processes, so the result matches train_policy up to
    floating-point summation order (pipeline.learning.distributed: the rank loop). `job_dir`: where the job and
    result go (default: a temporary folder, removed afterwards). Raises RuntimeError with the ranks' output tail if
    torchrun fails."""
    if nproc < 1:
        raise ValueError(f"nproc must be >= 1 (got {nproc})")
    if nproc > cfg.batch_size:
        raise ValueError(f"{nproc} processes for a global batch of {cfg.batch_size}: at most one per sample")
    owned = None
    if job_dir is None:
        owned = tempfile.TemporaryDirectory(prefix="xdiff-ddp-")
        job_dir = owned.name
    try:
        write_job(job_dir, chunks, cfg, kstar=kstar, feasible_demos=feasible_demos,
                  checkpoint_path=checkpoint_path, resume_from=resume_from)
        run_local(job_dir, nproc, timeout=timeout, env=env)
        return read_result(job_dir)
    finally:
        if owned is not None:
            owned.cleanup()


def read_result(job_dir) -> TrainResult:
    """The TrainResult of a finished torchrun job folder (rank 0's policy and result.json)."""
    policy, info = read_result_parts(job_dir)
    return TrainResult(policy, {k: list(map(float, v)) for k, v in info["losses"].items()}, int(info["steps"]),
                       None if info["checkpoint"] is None else Path(info["checkpoint"]),
                       dict(info["counted_fraction"]), list(info["step_seconds"]),
                       seconds_before_resume=float(info.get("seconds_before_resume", 0.0)))


def train_policy(chunks: ChunkSet, cfg: TrainConfig, *, kstar=None, feasible_demos: Optional[Iterable[str]] = None,
                 checkpoint_path=None, resume_from=None, snapshot_steps: Iterable[int] = (),
                 progress: Optional[Callable[[int, int], None]] = None) -> TrainResult:
    """Train `cfg.method` on `chunks` (robot and human chunks together).

    kstar: xdiffusion only, one k* per chunk of `chunks` (e.g. KStarResult.kstar_for(chunks)).
    feasible_demos: filtered only, the human demo ids the feasibility replay marked feasible.
    checkpoint_path: where to save (at the end and every cfg.checkpoint_every steps).
    resume_from: a checkpoint of the same method/config; training continues to cfg.num_steps with
        the saved weights, optimizer, EMA, step and random state, so the result equals an
        uninterrupted run.
    snapshot_steps: after each of these step counts, keep a copy of the EMA weights as a policy
        (TrainResult.snapshots): the points of a learning curve along this one schedule. Copying draws no random
        numbers, so the final policy is the same with or without snapshots. Checkpoints hold the snapshots
        taken so far, so a resumed run returns them all (DataError if resume_from lacks one it should hold).
    progress: called after every step with (steps done, cfg.num_steps), e.g. to report progress outside tqdm.
    """
    cfg.validate()
    snapshot_at = {int(s) for s in snapshot_steps}
    if any(s < 1 or s > cfg.num_steps for s in snapshot_at):
        raise ValueError(f"snapshot_steps must lie in [1, num_steps={cfg.num_steps}], got {sorted(snapshot_at)}")
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    stages, normalizer, generator = build_stages(chunks, cfg, kstar, feasible_demos)
    losses: dict[str, list[float]] = {s.name: [] for s in stages}
    start, seconds_before = 0, 0.0
    snapshots: dict[int, DiffusionPolicy] = {}

    def snapshot_policy() -> DiffusionPolicy:
        return DiffusionPolicy({s.name: copy.deepcopy(s.ema.model) for s in stages}, normalizer, cfg,
                               chunks.obs_shape, state_columns=chunks.state_columns,
                               action_columns=chunks.action_columns)

    if resume_from is not None:
        start, seconds_before, saved_snapshots = _restore(resume_from, cfg, stages, generator, losses)
        for k in sorted(s for s in snapshot_at if s <= start):
            if k not in saved_snapshots:
                raise DataError(f"checkpoint at step {start} holds no snapshot at step {k} (it holds "
                                f"{sorted(saved_snapshots)})", path=resume_from, field="snapshots")
            snapshots[k] = snapshot_policy()
            for name, net in snapshots[k].nets.items():
                net.load_state_dict(saved_snapshots[k][name])

    scheduler = make_train_scheduler(cfg.diffusion)
    K = cfg.diffusion.num_train_timesteps
    counted_total = {s.name: 0 for s in stages}
    seen_total = {s.name: 0 for s in stages}
    bar = tqdm(range(start, cfg.num_steps), disable=not cfg.progress, desc=f"train {cfg.method}",
               initial=start, total=cfg.num_steps)
    step_seconds: list[float] = []
    step_cpu_seconds: list[float] = []
    for step in bar:
        tic, cpu_tic = time.perf_counter(), time.process_time()
        lr = lr_at(step, cfg)
        for s in stages:
            loss, counted = train_step(s, cfg, scheduler, lr, generator)
            losses[s.name].append(loss)
            counted_total[s.name] += int(counted.sum())
            seen_total[s.name] += cfg.batch_size
        step_seconds.append(time.perf_counter() - tic)
        step_cpu_seconds.append(time.process_time() - cpu_tic)
        if step + 1 in snapshot_at:
            snapshots[step + 1] = snapshot_policy()
        if progress is not None:
            progress(step + 1, cfg.num_steps)
        if cfg.progress and (step % max(cfg.log_every, 1) == 0):
            bar.set_postfix(loss=f"{np.mean([v[-1] for v in losses.values()]):.4f}", lr=f"{lr:.2e}")
        if checkpoint_path is not None and cfg.checkpoint_every and (step + 1) % cfg.checkpoint_every == 0 \
                and step + 1 < cfg.num_steps:
            save_checkpoint(checkpoint_path,
                            _checkpoint_payload(cfg, stages, normalizer, chunks, step + 1, generator, losses,
                                                seconds_before + sum(step_seconds), snapshots))
    bar.close()
    saved = None
    if checkpoint_path is not None:
        saved = save_checkpoint(checkpoint_path, _checkpoint_payload(cfg, stages, normalizer, chunks,
                                                                       cfg.num_steps, generator, losses,
                                                                       seconds_before + sum(step_seconds),
                                                                       snapshots))
    policy = DiffusionPolicy({s.name: s.ema.model for s in stages}, normalizer, cfg, chunks.obs_shape,
                             state_columns=chunks.state_columns, action_columns=chunks.action_columns)
    counted = {n: counted_total[n] / max(seen_total[n], 1) for n in counted_total}
    for s in stages:
        if s.kstar is not None and cfg.kstar_sampling == "valid_pairs":
            counted[s.name] = float(_valid_pair_counts(s.kstar, K).sum()) / (K * len(s.kstar))
    return TrainResult(policy, losses, cfg.num_steps, saved, counted, step_seconds, step_cpu_seconds, snapshots,
                       seconds_before)


def _restore(path, cfg: TrainConfig, stages: list[_Stage], generator: torch.Generator,
             losses: dict[str, list[float]]) -> tuple[int, float, dict]:
    """Load a checkpoint's weights, optimizer, EMA, losses and random state into the stages: (step, the steps'
    wall seconds so far, its snapshots: step -> stage -> EMA state dict)."""
    payload = load_checkpoint(path)
    saved = to_dict(from_json(TrainConfig, payload["config_json"]))
    current = to_dict(cfg)
    for key in ("num_steps", "progress", "log_every", "checkpoint_every", "num_threads", "precision"):
        saved.pop(key), current.pop(key)
    if saved != current:
        diff = sorted(k for k in current if current[k] != saved.get(k))
        raise DataError(f"checkpoint config differs from the run's config in {diff}", path=path, field=diff[0])
    step = int(payload["step"])
    if step > cfg.num_steps:
        raise DataError(f"checkpoint is at step {step}, past num_steps={cfg.num_steps}", path=path, field="step")
    for s in stages:
        s.net.load_state_dict(payload["models"][s.name])
        s.ema.load_state_dict(payload["ema"][s.name])
        s.optimizer.load_state_dict(payload["optimizers"][s.name])
        losses[s.name] = payload["losses"][s.name].tolist()
    generator.set_state(payload["rng"])
    snapshots = {int(k): v for k, v in (payload.get("snapshots") or {}).items()}
    return step, float(payload.get("train_seconds", 0.0)), snapshots
