"""The heads one at a time (`Heads.remat_each`, train.remat blocks and stages) are the fused heads:
the same parameter tree, outputs, batch statistics and gradients."""

import jax
import jax.numpy as jnp
import numpy as np

from voxelkp_jax import sparse
from voxelkp_jax.model.heads import Heads
from voxelkp_jax.sparse import SparseVoxels

CHANNELS = 4
TOLERANCE = 1e-5


def voxels(seed=0, rows=30, capacity=70, shape=(8, 8)):
    """Two frames of `rows` random 2D sites each (the head grid's layout), random features."""
    rng = np.random.default_rng(seed)
    coords = np.concatenate([np.column_stack([np.full(rows, b), *np.unravel_index(
        rng.choice(np.prod(shape), size=rows, replace=False), shape)]) for b in range(2)])
    features = rng.normal(size=(len(coords), CHANNELS)).astype(np.float32)
    return SparseVoxels.from_coords(coords, features, spatial_shape=shape, batch_size=2,
                                    capacity=capacity)


def run(remat_each: bool, variables, x, train: bool):
    """(outputs, updated batch stats, gradients of a loss of all outputs w.r.t. parameters and
    input features)."""
    heads = Heads(CHANNELS, extra=("dir",), remat_each=remat_each)

    def loss(params, features):
        out, updates = heads.apply({**variables, "params": params}, x.replace(features=features),
                                   sparse.neighbor_table(x, 3), train=train,
                                   mutable=["batch_stats"])
        # a different weight per head and channel, so no head's gradient can stand in for another
        total = sum(jnp.sum(jnp.sin(value) * (i + 1)) for i, value in enumerate(out.values()))
        return total, (out, updates["batch_stats"])

    (_, (out, stats)), grads = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))(
        variables["params"], x.features)
    return out, stats, grads


def test_heads_one_at_a_time_are_the_fused_heads():
    x = voxels()

    def init(remat_each):
        heads = Heads(CHANNELS, extra=("dir",), remat_each=remat_each)
        return lambda x: heads.init(jax.random.key(0), x, sparse.neighbor_table(x, 3),
                                    train=False)

    # one compile, and the other tree's shapes traced without one (op by op, the two inits
    # dispatched every operation of the neighbour table and the convs apart)
    fused_init = jax.jit(init(False))(x)
    split_init = jax.eval_shape(init(True), x)
    assert jax.tree.map(jnp.shape, fused_init) == jax.tree.map(jnp.shape, split_init)
    # non-trivial running statistics, so eval's normalisation reads each head's own slice
    variables = {**fused_init, "batch_stats": jax.tree.map(
        lambda s: s + jnp.linspace(0.1, 0.9, s.size), fused_init["batch_stats"])}
    for train in (True, False):
        fused, split = run(False, variables, x, train), run(True, variables, x, train)
        for part_fused, part_split in zip(fused, split, strict=True):
            # float32 sums in another order, relative to the part's largest entry (the conv
            # bias's gradient is zero but for rounding: the batch norm subtracts it again)
            scale = max(float(np.abs(a).max()) for a in jax.tree.leaves(part_fused))
            for a, b in zip(jax.tree.leaves(part_fused), jax.tree.leaves(part_split),
                            strict=True):
                np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0,
                                           atol=TOLERANCE * scale)
        if train:  # each head updates its own channels' statistics: every channel moved
            stats = split[1]["bn"]["BatchNorm_0"]["mean"]
            assert np.all(stats != variables["batch_stats"]["bn"]["BatchNorm_0"]["mean"])
