"""Multi-process policy training: DistributedDataParallel launched through torchrun (torch.distributed.run).

    result = train_policy_ddp(chunks, cfg, nproc=2, kstar=ks)      # same call shape as train_policy
    result.policy.save(folder)                                      # the single-process model artifact

How a step matches the single-process one (pipeline.learning.training.train_policy):
  * every rank seeds the same generator and draws the whole global batch (cfg.batch_size sample indices, k and
    noise, in the single-process order), then runs forward/backward only on its own contiguous share;
  * a rank's loss is sum over its share of w_i l_i / max(sum over the global batch of w_i, 1), times the world
    size, so DDP's gradient average equals the single-process masked mean's gradient (the global weight sum is
    known on every rank: all ranks hold the global k and k*);
  * gradients are identical on all ranks after the all-reduce, so clipping, AdamW and EMA stay in lockstep.
The only difference is floating-point summation order (measured in tests/test_distributed_training.py).
Checkpoints (training.save_checkpoint) and the final artifact are written by rank 0 only.

Launch (training.train_method(..., nproc=N) -> training.train_policy_ddp, through
pipeline.learning.torchrun_job, which imports no training code: no import cycle): `train_policy_ddp` writes a job
folder (chunks.parquet, config.json, kstar.npy, feasible.json) and runs
`python -m torch.distributed.run --nproc-per-node N -m pipeline.learning.distributed <job folder>`; rank 0 writes
<job>/result/{policy/, result.json}. On a cluster the same job folder (on shared storage) is launched with
`torchrun_command(job, nproc, nnodes=2, node_rank=r, rdzv_endpoint="host:29400")` on every node (docs/deploy.md).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP

from pipeline.errors import DataError
from pipeline.io import atomic
from pipeline.learning.learning_config import TrainConfig
from pipeline.learning.data import ChunkSet
from pipeline.learning.methods import METHOD_TABLE
from pipeline.learning.noise import make_train_scheduler, noise_chunks
from pipeline.learning.policy import DiffusionPolicy
from pipeline.learning.store_training import train_from_store
from pipeline.learning.torchrun_job import JOB_FORMAT, read_job, torchrun_command, write_job  # noqa: F401
from pipeline.learning.training import (TrainResult, _checkpoint_payload, _draw_samples, _restore,
                                        _valid_pair_counts, build_stages, lr_at, masked_denoising_loss,
                                        read_result, save_checkpoint, train_policy_ddp)  # noqa: F401


# --- one rank ------------------------------------------------------------------------------------------------

def _shares(batch: int, world: int) -> list[slice]:
    """Contiguous shares of the global batch, sizes differing by at most one."""
    bounds = np.linspace(0, batch, world + 1).round().astype(int)
    return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


def _device(backend: str, local_rank: int) -> torch.device:
    if backend == "nccl":
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def train_rank(chunks: ChunkSet, cfg: TrainConfig, *, kstar=None, feasible_demos=None, checkpoint_path=None,
               resume_from=None) -> Optional[TrainResult]:
    """The body every rank runs inside an initialized process group. Returns the TrainResult on rank 0."""
    rank, world = dist.get_rank(), dist.get_world_size()
    cfg.validate()
    if world > cfg.batch_size:
        raise ValueError(f"{world} processes for a global batch of {cfg.batch_size}: at most one per sample")
    backend = dist.get_backend()
    device = _device(backend, int(os.environ.get("LOCAL_RANK", 0)))
    torch.set_num_threads(int(cfg.num_threads) if cfg.num_threads else
                          max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", world))))

    # Same order of seeding and construction as train_policy: identical initial weights on every rank.
    stages, normalizer, generator = build_stages(chunks, cfg, kstar, feasible_demos)
    prior: dict[str, list[float]] = {s.name: [] for s in stages}
    start, seconds_before, _ = (_restore(resume_from, cfg, stages, generator, prior) if resume_from is not None
                                else (0, 0.0, {}))
    for s in stages:  # optimizer state moves with the parameters
        s.net.to(device)
        s.ema.model.to(device)
    wrapped = {s.name: DDP(s.net, device_ids=[device.index] if device.type == "cuda" else None) for s in stages}

    scheduler = make_train_scheduler(cfg.diffusion)
    K, mine = cfg.diffusion.num_train_timesteps, _shares(cfg.batch_size, world)[rank]
    # Per step and stage: this rank's sum of w_i l_i, and the global weight sum (the same on every rank).
    numerators = {s.name: [] for s in stages}
    weight_sums = {s.name: [] for s in stages}
    counted_total = {s.name: 0 for s in stages}
    step_seconds: list[float] = []

    def global_losses() -> dict[str, list[float]]:
        out = {}
        for s in stages:
            total = torch.tensor(numerators[s.name], dtype=torch.float64, device=device)
            dist.all_reduce(total)
            denom = torch.tensor(weight_sums[s.name], dtype=torch.float64, device=device).clamp_min(1.0)
            out[s.name] = prior[s.name] + (total / denom).cpu().tolist()
        return out

    for step in range(start, cfg.num_steps):
        tic = time.perf_counter()
        lr = lr_at(step, cfg)
        for s in stages:
            idx_all, k_all = _draw_samples(s, cfg, K, generator)  # the global batch, as in train_policy
            eps_all = torch.randn(s.actions[idx_all].shape, generator=generator)
            global_weight = float(len(k_all) if s.kstar is None else int((k_all >= s.kstar[idx_all]).sum()))
            idx, k, eps = idx_all[mine], k_all[mine].to(device), eps_all[mine].to(device)
            clean, obs = s.actions[idx].to(device), s.obs[idx].to(device)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16"):
                pred = wrapped[s.name](noise_chunks(scheduler, clean, k, eps), k, obs)
            pred = pred.float()
            local_mean, counted = masked_denoising_loss(pred, eps, k, None if s.kstar is None
                                                        else s.kstar[idx].to(device))
            local_weight = float(counted.sum())
            local_sum = local_mean * max(local_weight, 1.0)
            loss = local_sum * (world / max(global_weight, 1.0))
            for group in s.optimizer.param_groups:
                group["lr"] = lr
            s.optimizer.zero_grad(set_to_none=True)
            loss.backward()  # DDP all-reduces (averages) the gradients here
            torch.nn.utils.clip_grad_norm_(s.net.parameters(), cfg.optim.grad_clip_norm)
            s.optimizer.step()
            s.ema.update(s.net)
            numerators[s.name].append(float(local_sum.detach()))
            weight_sums[s.name].append(global_weight)
            counted_total[s.name] += int(global_weight)
        step_seconds.append(time.perf_counter() - tic)
        if checkpoint_path is not None and cfg.checkpoint_every and (step + 1) % cfg.checkpoint_every == 0 \
                and step + 1 < cfg.num_steps:
            losses = global_losses()  # collective: every rank reaches it at the same step
            if rank == 0:
                save_checkpoint(checkpoint_path, _checkpoint_payload(cfg, stages, normalizer, chunks, step + 1,
                                                              generator, losses, seconds_before + sum(step_seconds)))
    losses = global_losses()
    if rank != 0:
        return None
    saved = None
    if checkpoint_path is not None:
        saved = save_checkpoint(checkpoint_path, _checkpoint_payload(cfg, stages, normalizer, chunks, cfg.num_steps,
                                                              generator, losses, seconds_before + sum(step_seconds)))
    policy = DiffusionPolicy({s.name: s.ema.model.cpu() for s in stages}, normalizer, cfg, chunks.obs_shape,
                             state_columns=chunks.state_columns, action_columns=chunks.action_columns)
    steps_run = max(cfg.num_steps - start, 1)
    counted = {n: counted_total[n] / (steps_run * cfg.batch_size) for n in counted_total}
    for s in stages:
        if s.kstar is not None and cfg.kstar_sampling == "valid_pairs":
            counted[s.name] = float(_valid_pair_counts(s.kstar, K).sum()) / (K * len(s.kstar))
    return TrainResult(policy, losses, cfg.num_steps, saved, counted, step_seconds,
                       seconds_before_resume=seconds_before)


# --- entry point of each torchrun process ---------------------------------------------------------------------

def run_job(job_dir) -> None:
    """What `python -m pipeline.learning.distributed <job>` runs in every rank (torchrun sets RANK, WORLD_SIZE,
    MASTER_ADDR/PORT). Rank 0 writes <job>/result/policy (DiffusionPolicy.save) and <job>/result/result.json."""
    chunks, cfg, kstar, feasible, meta = read_job(job_dir)
    backend = "nccl" if torch.cuda.is_available() and dist.is_nccl_available() else "gloo"
    dist.init_process_group(backend)
    try:
        result = train_rank(chunks, cfg, kstar=kstar, feasible_demos=feasible,
                            checkpoint_path=meta["checkpoint_path"], resume_from=meta["resume_from"])
        if result is not None:
            out = Path(job_dir) / "result"
            result.policy.save(out / "policy")
            atomic.write_json(out / "result.json", {
                "losses": result.losses, "steps": result.steps, "counted_fraction": result.counted_fraction,
                "step_seconds": result.step_seconds, "seconds_before_resume": result.seconds_before_resume,
                "world_size": dist.get_world_size(), "backend": backend,
                "checkpoint": None if result.checkpoint is None else str(result.checkpoint)})
        dist.barrier()
    finally:
        dist.destroy_process_group()


def train_method_from_store(store, run_cfg, method: str, task: str, *, nproc: int = 1, seed: Optional[int] = None,
                            **kwargs) -> TrainResult:
    """`xdiff train`: store_training.train_from_store (the asset's and the bench's path), on `nproc` processes;
    DataError where the image method finds no robot and human demos with stored images."""
    trained = train_from_store(store, run_cfg, method, task, nproc=nproc, seed=seed, **kwargs)
    if trained.result is None:
        raise DataError(trained.reason, path=str(store.asset_path(METHOD_TABLE[method].chunk_table, task)),
                        field="observations")
    return trained.result


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print("usage: torchrun --nproc-per-node N -m pipeline.learning.distributed <job folder>", file=sys.stderr)
        return 2
    run_job(args[0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
