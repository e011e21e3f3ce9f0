"""Index structures kept for the backward pass: the integer arrays a sparse operator derives from
coordinates (output sites and masks, pair schedules, partitions, collapse slots).

They carry no gradient and cost sorts and searches to make. So they are named here, and a
rematerialised part (`voxelkp_jax.nn.remat`) keeps what carries this name and recomputes only the
arithmetic. Outside rematerialisation the name changes nothing. They are int32, but not always
small: a pair schedule has room for every possible pair (two int32 per position, 104 bytes a row
for a 3x3x3 SubM conv, 496 for a 5x5x5 one, against 64 to 512 bytes a row of float32 features),
as the plain network keeps it too (a sparse conv's VJP reads it); the paper step under `blocks`
needs less memory keeping them than recomputing them (docs/performance.md, Training memory).
"""

from __future__ import annotations

from jax.ad_checkpoint import checkpoint_name

INDEX_NAME = "sparse_index"


def kept_index(tree):
    """`tree` (arrays or a pytree of them) unchanged, named `INDEX_NAME`."""
    return checkpoint_name(tree, INDEX_NAME)
