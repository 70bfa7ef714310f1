"""Interoperability with the field's tools: LeRobot v3.0 datasets (export/import) and Rerun recordings.

- `lerobot_dataset`: write and read LeRobot codebase v3.0 datasets with pyarrow and PyAV only
  (no `lerobot` dependency); import a dataset's Panda episodes as raw robot demos.
- `rerun_view`: a Rerun recording of one demo (cameras, keypoints, 3D hand, TCP path, objects, k*)
  or of a simulated rollout.
- `sources`: the one place that reads pipeline outputs (or recomputes them from raw data).
"""
