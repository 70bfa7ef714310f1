"""X-Diffusion pipeline library (pure Python, never imports Dagster).

Read top-down, one demo travels through:
  sim/        simulated Panda world: sample data source, ground truth, evaluation bench
  io/         the raw data format (docs/data-format.md): readers, writers, atomic writes
  geometry/   calibration -> keypoint ingestion -> triangulation -> retargeting -> feasibility replay
  learning/   chunks, normalizers, Diffusion Policy, embodiment classifier, k* annotation, methods
"""

__version__ = "0.1.0"
