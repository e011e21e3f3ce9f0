"""The component ablation on 2 CPU cores (experiments/sweeps/cpu_scale.py)."""

from experiments.sweeps import cpu_scale, paper_components


def get_sweep():
    return cpu_scale.on_cpu(paper_components.get_sweep())
