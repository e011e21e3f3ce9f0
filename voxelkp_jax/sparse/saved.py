"""Index structures kept for the backward pass: the integer arrays a sparse operator derives from
coordinates (output sites and masks, pair schedules, partitions, collapse slots).

They carry no gradient and cost sorts and searches to make, which dominate a recomputed part on
a CPU, while they are small beside the features (int32 per row or per pair). So they are named
here, and a rematerialised part (`voxelkp_jax.nn.remat`) keeps what carries this name and
recomputes only the arithmetic. Outside rematerialisation the name changes nothing.
"""

from __future__ import annotations

from jax.ad_checkpoint import checkpoint_name

INDEX_NAME = "sparse_index"


def kept_index(tree):
    """`tree` (arrays or a pytree of them) unchanged, named `INDEX_NAME`."""
    return checkpoint_name(tree, INDEX_NAME)
