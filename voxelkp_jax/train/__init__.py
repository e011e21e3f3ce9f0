"""Training: targets, losses, optimizer, train state and step, checkpoints and run folders.

`restore(workdir, step=None) -> (config, variables)` is the way to get a trained model
(`restore_step` also says which step it restored).
"""

from voxelkp_jax.train.checkpoint import restore, restore_step

__all__ = ["restore", "restore_step"]
