"""Box and stratified attention against brute-force per-voxel NumPy attention."""

import jax
import jax.numpy as jnp
import numpy as np

from voxelkp_jax.nn.attention import AttentionBlock, BoxSelfAttention, StratifiedSelfAttention
from voxelkp_jax.sparse import SparseVoxels
from voxelkp_jax.sparse.partition import box_partition, stratified_partition

SHAPE, BOX, HEADS, C = (4, 14, 14), (2, 6, 6), 2, 8


def random_rows(seed, n, capacity, batch_size=2):
    """Unique coords (random order) and features, zero padding rows at random positions."""
    rng = np.random.default_rng(seed)
    flat = rng.choice(batch_size * np.prod(SHAPE), size=n, replace=False)
    coords = np.zeros((capacity, 4), np.int32)
    features = np.zeros((capacity, C), np.float32)
    rows = rng.permutation(capacity)[:n]
    coords[rows] = np.column_stack(np.unravel_index(flat, (batch_size, *SHAPE)))
    features[rows] = rng.normal(size=(n, C))
    mask = np.zeros(capacity, bool)
    mask[rows] = True
    return coords, features, mask


def dense(params, name, x):
    return x @ np.asarray(params[name]["kernel"]) + np.asarray(params[name]["bias"])


def reference_attention(params, features, key_sets):
    """out[i] = proj(sum_j softmax_j(q_i . k_j / sqrt(d)) v_j) over key_sets[i] = (key feats)."""
    q = dense(params, "query", features).reshape(len(features), HEADS, -1)
    out = np.zeros((len(features), C), np.float32)
    for i, keys in key_sets.items():
        k = dense(params, "key", keys).reshape(len(keys), HEADS, -1)
        v = dense(params, "value", keys).reshape(len(keys), HEADS, -1)
        logits = np.einsum("hd,khd->hk", q[i], k) / np.sqrt(q.shape[-1])
        weights = np.exp(logits - logits.max(-1, keepdims=True))
        weights /= weights.sum(-1, keepdims=True)
        out[i] = np.einsum("hk,khd->hd", weights, v).reshape(-1)
    return dense(params, "out", out)


def same_box(coords, mask, i, box):
    return np.flatnonzero(mask & (coords[:, 0] == coords[i, 0])
                          & np.all(coords[:, 1:] // box == coords[i, 1:] // box, axis=1))


def test_box_attention_matches_brute_force_and_never_mixes_boxes_or_samples():
    coords, features, mask = random_rows(0, 150, 180)
    part = box_partition(coords, mask, spatial_shape=SHAPE, batch_size=2, box_size=BOX)
    module = BoxSelfAttention(HEADS)
    variables = module.init(jax.random.key(0), features, part)
    out = np.asarray(module.apply(variables, features, part))
    keys = {i: features[same_box(coords, mask, i, BOX)] for i in np.flatnonzero(mask)}
    expected = reference_attention(variables["params"], features, keys)
    np.testing.assert_allclose(out[mask], expected[mask], rtol=1e-4, atol=1e-5)


def test_attention_block_ignores_row_order_and_padding():
    coords, features, mask = random_rows(1, 120, 130)
    x = SparseVoxels(jnp.asarray(features), jnp.asarray(coords), jnp.asarray(mask), SHAPE, 2)
    block = AttentionBlock(HEADS)
    part = box_partition(x.coords, x.mask, spatial_shape=SHAPE, batch_size=2, box_size=BOX)
    variables = block.init(jax.random.key(1), x, part)
    y = np.asarray(block.apply(variables, x, part).features)

    perm = np.random.default_rng(2).permutation(130)
    pad = 50
    other = SparseVoxels(jnp.asarray(np.concatenate([features[perm], np.ones((pad, C))])),
                         jnp.asarray(np.concatenate([coords[perm], np.ones((pad, 4), np.int32)])),
                         jnp.asarray(np.concatenate([mask[perm], np.zeros(pad, bool)])), SHAPE, 2)
    other_part = box_partition(other.coords, other.mask, spatial_shape=SHAPE, batch_size=2,
                               box_size=BOX)
    y_other = np.asarray(block.apply(variables, other, other_part).features)
    np.testing.assert_allclose(y_other[:130][np.argsort(perm)][mask], y[mask], rtol=1e-5, atol=1e-6)
    assert np.all(y_other[~np.asarray(other.mask)] == 0)


def test_stratified_attention_matches_brute_force():
    window, stride = (4, 12, 12), 2
    coords, features, mask = random_rows(3, 160, 170)
    part = stratified_partition(coords, mask, spatial_shape=SHAPE, batch_size=2, box_size=BOX,
                                window_size=window, pool_stride=stride)
    module = StratifiedSelfAttention(HEADS)
    variables = module.init(jax.random.key(3), features, part)
    out = np.asarray(module.apply(variables, features, part))

    cells = {}
    for i in np.flatnonzero(mask):
        cells.setdefault((coords[i, 0], *(coords[i, 1:] // stride)), []).append(i)
    pooled = {cell: features[rows].mean(0) for cell, rows in cells.items()}
    keys = {}
    for i in np.flatnonzero(mask):
        far = [f for (b, *cell), f in pooled.items() if b == coords[i, 0] and all(
            np.array(cell) * stride // window == coords[i, 1:] // window)]
        keys[i] = np.concatenate([features[same_box(coords, mask, i, BOX)], np.stack(far)])
    expected = reference_attention(variables["params"], features, keys)
    np.testing.assert_allclose(out[mask], expected[mask], rtol=1e-4, atol=1e-5)
