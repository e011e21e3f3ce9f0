"""Training: targets, losses, optimizer, train state and step, checkpoints and run folders.

`restore(workdir, step=None) -> (config, variables)` is the way to get a trained model.
"""

from voxelkp_jax.train.checkpoint import restore

__all__ = ["restore"]
