"""Stage assets, one module per group of stages; each asset is declared in pipeline/stages.py (its partitions,
inputs, config reads and code version), and its body calls one pipeline/ function."""
