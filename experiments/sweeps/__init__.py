"""Sweep files for `python -m experiments.sweep`: the paper's three ablation tables, at the paper's
scale (paper_*.py, for a GPU) and at a scale that trains on 2 CPU cores (cpu_*.py)."""
