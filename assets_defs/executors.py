"""Executors sized to the machine: multiprocess for per-demo runs, in-process for training."""

from __future__ import annotations

import os

import dagster as dg

CPU_COUNT = max(1, os.cpu_count() or 1)

# Per-demo jobs accept either executor through run config; their default is multiprocess with
# one step process per core. The forkserver preloads the definitions (numpy, torch, pipeline),
# so a step process starts in well under a second instead of re-importing everything.
per_demo_executor = dg.multi_or_in_process_executor
MULTIPROCESS_EXECUTION = {"multiprocess": {
    "max_concurrent": CPU_COUNT,
    "start_method": {"forkserver": {"preload_modules": ["assets_defs.definitions"]}},
}}
IN_PROCESS_EXECUTION = {"in_process": {}}


def per_demo_execution(in_process: bool = False) -> dict:
    return {"execution": {"config": IN_PROCESS_EXECUTION if in_process else MULTIPROCESS_EXECUTION}}


# Training steps form a chain and already use every core through torch threads.
training_executor = dg.in_process_executor
