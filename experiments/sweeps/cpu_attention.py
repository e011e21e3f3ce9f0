"""The attention ablation on 2 CPU cores (experiments/sweeps/cpu_scale.py)."""

from experiments.sweeps import cpu_scale, paper_attention


def get_sweep():
    return cpu_scale.on_cpu(paper_attention.get_sweep())
