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

Launch: `train_policy_ddp` writes a job folder (chunks.parquet, config.json, kstar.npy, feasible.json) and runs
`python -m torch.distributed.run --nproc-per-node N -m pipeline.learning.distributed <job folder>`; rank 0 writes
<job>/result/{policy/, result.json}. On a cluster the same job folder (on shared storage) is launched with
`torchrun_command(job, nproc, nnodes=2, node_rank=r, rdzv_endpoint="host:29400")` on every node (docs/deploy.md).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterable, Optional, Sequence

import numpy as np
import torch

from pipeline.errors import DataError
from pipeline.io import atomic
from pipeline.learning.learning_config import TrainConfig, from_json, to_json
from pipeline.learning.data import ChunkSet
from pipeline.learning.noise import make_train_scheduler, noise_chunks
from pipeline.learning.policy import DiffusionPolicy
from pipeline.learning.training import (TrainResult, _checkpoint_payload, _draw_samples, _restore,
                                        _valid_pair_counts, build_stages, lr_at, masked_denoising_loss,
                                        save_checkpoint)

JOB_FORMAT = "xdiff-ddp-job-1"


# --- the job folder ----------------------------------------------------------------------------------------

def write_job(job_dir, chunks: ChunkSet, cfg: TrainConfig, *, kstar=None,
              feasible_demos: Optional[Iterable[str]] = None, checkpoint_path=None, resume_from=None) -> Path:
    """Everything a rank needs, as plain files: the chunks (parquet), the config (json), k* (npy, no pickle)."""
    import pyarrow.parquet as pq

    job = Path(job_dir)
    job.mkdir(parents=True, exist_ok=True)
    with atomic.atomic_path(job / "chunks.parquet") as tmp:
        pq.write_table(chunks.to_arrow(), tmp)
    if kstar is not None:
        with atomic.atomic_path(job / "kstar.npy") as tmp:
            with open(tmp, "wb") as fh:
                np.save(fh, np.asarray(kstar, dtype=np.int64).ravel(), allow_pickle=False)
    atomic.write_json(job / "job.json", {
        "format": JOB_FORMAT, "config_json": to_json(cfg),
        "feasible_demos": None if feasible_demos is None else sorted(map(str, feasible_demos)),
        "checkpoint_path": None if checkpoint_path is None else str(Path(checkpoint_path).resolve()),
        "resume_from": None if resume_from is None else str(Path(resume_from).resolve())})
    return job


def _read_job(job_dir) -> tuple[ChunkSet, TrainConfig, Optional[np.ndarray], Optional[list[str]], dict]:
    import pyarrow.parquet as pq

    job = Path(job_dir)
    meta_path = job / "job.json"
    if not meta_path.is_file():
        raise DataError("not a training job folder (job.json is missing)", path=job)
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != JOB_FORMAT:
        raise DataError(f"not a {JOB_FORMAT} job", path=meta_path, field="format")
    chunks = ChunkSet.from_arrow(pq.read_table(job / "chunks.parquet"))
    kstar = np.load(job / "kstar.npy", allow_pickle=False) if (job / "kstar.npy").is_file() else None
    return chunks, from_json(TrainConfig, meta["config_json"]), kstar, meta["feasible_demos"], meta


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
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel as DDP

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
    start, seconds_before = (_restore(resume_from, cfg, stages, generator, prior) if resume_from is not None
                             else (0, 0.0))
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
    import torch.distributed as dist

    chunks, cfg, kstar, feasible, meta = _read_job(job_dir)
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
                "step_seconds": result.step_seconds, "world_size": dist.get_world_size(), "backend": backend,
                "checkpoint": None if result.checkpoint is None else str(result.checkpoint)})
        dist.barrier()
    finally:
        dist.destroy_process_group()


def _free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def torchrun_command(job_dir, nproc: int, *, nnodes: int = 1, node_rank: int = 0,
                     rdzv_endpoint: Optional[str] = None, python: str = sys.executable) -> list[str]:
    """The torchrun command line for a job folder. One node: a static rendezvous on 127.0.0.1 and a free port.
    Several nodes: the c10d rendezvous at `rdzv_endpoint` ("host:port", reachable from every node)."""
    if nproc < 1 or nnodes < 1:
        raise ValueError(f"nproc and nnodes must be >= 1 (got {nproc}, {nnodes})")
    cmd = [python, "-m", "torch.distributed.run", f"--nproc-per-node={nproc}", f"--nnodes={nnodes}"]
    if nnodes == 1 and rdzv_endpoint is None:
        cmd += ["--node-rank=0", "--master-addr=127.0.0.1", f"--master-port={_free_loopback_port()}"]
    else:
        if rdzv_endpoint is None:
            raise ValueError("several nodes need rdzv_endpoint='host:port'")
        cmd += ["--rdzv-backend=c10d", f"--rdzv-endpoint={rdzv_endpoint}", "--rdzv-id=xdiff-train",
                f"--node-rank={node_rank}"]
    return cmd + ["-m", "pipeline.learning.distributed", str(Path(job_dir).resolve())]


def read_result(job_dir) -> TrainResult:
    out = Path(job_dir) / "result"
    if not (out / "result.json").is_file():
        raise DataError("distributed training left no result (see the ranks' output)", path=out)
    info = json.loads((out / "result.json").read_text())
    policy = DiffusionPolicy.load(out / "policy")
    return TrainResult(policy, {k: list(map(float, v)) for k, v in info["losses"].items()}, int(info["steps"]),
                       None if info["checkpoint"] is None else Path(info["checkpoint"]),
                       dict(info["counted_fraction"]), list(info["step_seconds"]))


def train_policy_ddp(chunks: ChunkSet, cfg: TrainConfig, nproc: int, *, kstar=None,
                     feasible_demos: Optional[Iterable[str]] = None, checkpoint_path=None, resume_from=None,
                     job_dir=None, timeout: Optional[float] = None, env: Optional[dict] = None) -> TrainResult:
    """train_policy on `nproc` local processes (torchrun, gloo on CPU / nccl on GPUs); same arguments and result.

    The global batch is cfg.batch_size, split across the processes, so the result matches train_policy up to
    floating-point summation order. `job_dir`: where the job and result go (default: a temporary folder,
    removed afterwards). Raises RuntimeError with the ranks' output tail if torchrun fails."""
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
        child_env = {**os.environ, **(env or {})}
        child_env.setdefault("GLOO_SOCKET_IFNAME", "lo")  # one node: gloo stays on loopback
        child_env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // nproc)))
        proc = subprocess.run(torchrun_command(job_dir, nproc), env=child_env, capture_output=True, text=True,
                              timeout=timeout)
        if proc.returncode != 0:
            raise RuntimeError(f"torchrun exited with {proc.returncode}:\n{(proc.stdout + proc.stderr)[-4000:]}")
        return read_result(job_dir)
    finally:
        if owned is not None:
            owned.cleanup()


def train_method_ddp(chunks: ChunkSet, cfg: TrainConfig, nproc: int, *, kstar=None,
                     feasible: Optional[dict] = None, **kwargs) -> TrainResult:
    """training.train_method on `nproc` processes: the same method-table handling (k* and feasible demos)."""
    from pipeline.learning.methods import METHOD_TABLE

    spec = METHOD_TABLE[cfg.method]
    if spec.needs_kstar and kstar is None:
        raise ValueError(f"{cfg.method} needs k* (a KStarResult from annotate_kstar)")
    human = set(chunks.demos("human"))
    return train_policy_ddp(chunks, cfg, nproc, kstar=kstar.kstar_for(chunks) if spec.needs_kstar else None,
                            feasible_demos=sorted(d for d, ok in (feasible or {}).items() if ok and d in human)
                            if spec.needs_feasible else None, **kwargs)


def train_method_from_store(store, run_cfg, method: str, task: str, *, nproc: int = 1, seed: Optional[int] = None,
                            **kwargs) -> TrainResult:
    """Train one method on one task from the output store's fan-in tables (what its policy asset reads):
    `training_chunks/<task>.parquet` (`keypoint_chunks` for point states) and, for methods that need k*,
    `kstar_annotations/<task>`.
    nproc == 1 trains in this process (training.train_method); more go through torchrun."""
    from pipeline.learning.data import feasible_demos_of
    from pipeline.learning.kstar import KStarResult
    from pipeline.learning.methods import METHOD_TABLE
    from pipeline.learning.training import train_method

    if method not in METHOD_TABLE:
        raise ValueError(f"unknown method {method!r}; one of {sorted(METHOD_TABLE)}")
    spec = METHOD_TABLE[method]
    if spec.state_kind == "image":
        raise ValueError(f"{method} trains on stored masked images; train it through the {spec.asset} asset")
    for asset in (spec.chunk_table, *(["kstar_annotations"] if spec.needs_kstar else [])):
        if not store.exists(asset, task):
            raise DataError(f"{asset} of task {task!r} is not in the store (materialize the training group first)",
                            path=str(store.asset_path(asset, task)), field=asset)
    table = store.read_table(spec.chunk_table, task)
    chunks, feasible = ChunkSet.from_arrow(table), {d: True for d in feasible_demos_of(table)}
    kstar = KStarResult.from_frame(store.read_frame("kstar_annotations", task)) if spec.needs_kstar else None
    cfg = run_cfg.train_config(method, seed)
    if nproc == 1:
        return train_method(chunks, cfg, kstar=kstar, feasible=feasible)
    return train_method_ddp(chunks, cfg, nproc, kstar=kstar, feasible=feasible, **kwargs)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print("usage: torchrun --nproc-per-node N -m pipeline.learning.distributed <job folder>", file=sys.stderr)
        return 2
    run_job(args[0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
