"""voxelkp-jax: VoxelKP (fully sparse 3D human keypoint estimation from LiDAR) in JAX and Flax.

Data flows one way: points -> voxels (`sparse`) -> 3D backbone, BEV, 2D neck and heads (`nn`,
`model`) -> decoded humans -> `metrics`. `data` produces frame records and batches, `evaluation`
scores predictors on them; `experiments/` wires it up.
"""

__version__ = "0.1.0"
