"""The BEV ablation on 2 CPU cores (experiments/sweeps/cpu_scale.py), naive3d sized for the demo
model's capacities."""

from experiments.configs import synthetic_demo
from experiments.sweeps import cpu_scale, paper_bev


def get_sweep():
    return cpu_scale.on_cpu(paper_bev.bev_sweep(synthetic_demo.get_config().model.capacities))
