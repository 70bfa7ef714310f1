"""Dagster asset graph over the `pipeline/` library (issue #5).

Assets are thin: they read their inputs, call one `pipeline/` function and hand the result
to an IO manager. `definitions.py` holds the `Definitions` object that `workspace.yaml` loads.
"""
