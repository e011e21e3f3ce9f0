"""The component ablation on 2 CPU cores (experiments/sweeps/cpu_scale.py), with the full model
trained a second time from another seed: at this scale the rows lie closer together than one
run's seed can move them, and the repeat shows by how much."""

from experiments.sweeps import cpu_scale, paper_components


def get_sweep():
    sweep = cpu_scale.on_cpu(paper_components.get_sweep())
    return {**sweep, "runs": {**sweep["runs"], "voxelkp_seed1": {"train.seed": 1}}}
