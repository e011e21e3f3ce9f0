"""experiments.bench.model_flops counts active work: conv pairs against a brute-force count from
the tap equations, Dense rows that hold input."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.model_flops import flops_by_component, useful_flops
from voxelkp_jax.nn.conv import SparseConv, SubMConv
from voxelkp_jax.sparse.testing import random_voxels


class TinyNet(nn.Module):
    @nn.compact
    def __call__(self, x):
        x = SubMConv(5, name="subm")(x)
        x = SparseConv(6, kernel_size=3, strides=2, padding=1, out_capacity=200, name="down")(x)[0]
        return nn.Dense(7, name="dense")(x.features)


OUT_SHAPE = (3, 4, 4)  # (6, 7, 8) under kernel 3, stride 2, padding 1


def _subm_pairs(coords):
    sites = {tuple(c) for c in coords}
    offsets = [np.subtract(r, 1) for r in np.ndindex(3, 3, 3)]
    return sum((b, *np.add(h, o)) in sites for b, *h in coords for o in offsets)


def _strided_pairs(coords):
    """(output site, input row) pairs of the k3 s2 p1 conv: q * 2 - 1 + r = h."""
    pairs = []
    for row, (b, *h) in enumerate(coords):
        for r in np.ndindex(3, 3, 3):
            twice_q = np.add(h, 1) - np.array(r)
            q = twice_q // 2
            if np.all(twice_q % 2 == 0) and np.all(q >= 0) and np.all(q < OUT_SHAPE):
                pairs.append(((b, *q), row))
    return pairs


def test_counts_active_pairs_and_non_empty_rows():
    x = random_voxels(3, spatial_shape=(6, 7, 8), batch_size=2, num_active=40, capacity=120,
                      channels=3)
    x = x.replace(features=jnp.where(x.mask[:, None], x.features, 0))
    model = TinyNet()
    variables = model.init(jax.random.key(0), x)
    per_layer = useful_flops(model.apply, variables, x)

    coords = np.asarray(x.coords)[np.asarray(x.mask)]
    strided = _strided_pairs(coords)
    assert per_layer[("subm",)] == 2 * _subm_pairs(coords) * 3 * 5
    assert per_layer[("down",)] == 2 * len(strided) * 5 * 6
    # the Dense layer reads the strided conv's rows: its active output sites hold input
    assert per_layer[("dense",)] == 2 * len({q for q, _ in strided}) * 6 * 7

    totals = flops_by_component(per_layer, {"convs": ("subm", "down"), "head": ("dense",)})
    assert totals["convs"] == per_layer[("subm",)] + per_layer[("down",)]
    assert totals["head"] == per_layer[("dense",)]
    assert totals["total"] == sum(per_layer.values())
