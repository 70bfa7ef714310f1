"""The torchrun job folder and its launcher: what a multi-process training needs on disk, the torchrun command
line, and the rank-0 result read back. No training code here (pipeline.learning.distributed is the rank loop, the
module torchrun runs), so pipeline.learning.training launches a job through this module without an import cycle:

    training -> torchrun_job      distributed -> training, torchrun_job

Job folder: job.json (format, config, feasible demos, checkpoint paths), chunks.parquet, kstar.npy (no pickle);
rank 0 writes <job>/result/{policy/, result.json}.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path
from typing import Iterable, Optional

import numpy as np
import pyarrow.parquet as pq

from pipeline.errors import DataError
from pipeline.io import atomic
from pipeline.learning.data import ChunkSet
from pipeline.learning.learning_config import TrainConfig, from_json, to_json
from pipeline.learning.policy import DiffusionPolicy

JOB_FORMAT = "xdiff-ddp-job-1"
RANK_MODULE = "pipeline.learning.distributed"  # what every torchrun process runs (`-m`)


def write_job(job_dir, chunks: ChunkSet, cfg: TrainConfig, *, kstar=None,
              feasible_demos: Optional[Iterable[str]] = None, checkpoint_path=None, resume_from=None) -> Path:
    """Everything a rank needs, as plain files: the chunks (parquet), the config (json), k* (npy, no pickle)."""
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


def read_job(job_dir) -> tuple[ChunkSet, TrainConfig, Optional[np.ndarray], Optional[list[str]], dict]:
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
    return cmd + ["-m", RANK_MODULE, str(Path(job_dir).resolve())]


def run_local(job_dir, nproc: int, *, timeout: Optional[float] = None, env: Optional[dict] = None) -> None:
    """Run a written job folder on `nproc` local processes (gloo on loopback / nccl on GPUs). Raises RuntimeError
    with the ranks' output tail if torchrun fails."""
    child_env = {**os.environ, **(env or {})}
    child_env.setdefault("GLOO_SOCKET_IFNAME", "lo")  # one node: gloo stays on loopback
    child_env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // nproc)))
    proc = subprocess.run(torchrun_command(job_dir, nproc), env=child_env, capture_output=True, text=True,
                          timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"torchrun exited with {proc.returncode}:\n{(proc.stdout + proc.stderr)[-4000:]}")


def read_result_parts(job_dir) -> tuple[DiffusionPolicy, dict]:
    """Rank 0's policy and result.json of a finished job."""
    out = Path(job_dir) / "result"
    if not (out / "result.json").is_file():
        raise DataError("distributed training left no result (see the ranks' output)", path=out)
    return DiffusionPolicy.load(out / "policy"), json.loads((out / "result.json").read_text())
