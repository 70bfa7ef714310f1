"""Stage assets, one module per stage. A module whose `pipeline/` functions do not exist yet
raises ModuleNotFoundError/ImportError on import and is left out of the graph (see graph.py)."""
