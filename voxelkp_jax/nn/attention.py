"""Box self-attention and stratified attention inside a pre-norm transformer block
(docs/design.md, Network).

Attention runs on the packed layout of a partition (`voxelkp_jax.sparse.partition`): each box's
voxels sit in one row of a [num_boxes, box_volume] table, so the softmax over a box's variable-size
voxel set is a masked softmax over that row. No positional encoding, as in the released code.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from voxelkp_jax.sparse import SparseVoxels
from voxelkp_jax.sparse.partition import BoxPartition, StratifiedPartition

LAYER_NORM_EPSILON = 1e-5  # PyTorch's nn.LayerNorm default


def masked_attention(q: jax.Array, k: jax.Array, v: jax.Array, key_valid: jax.Array) -> jax.Array:
    """Multi-head attention of each packed query over the valid keys of its group.

    Args:
      q: [G, Q, H, d] queries; k, v: [G, K, H, d]; key_valid: [G, K] bool.
    Returns:
      [G, Q, H, d]. Groups without a valid key give a uniform average (never read back).
    """
    logits = jnp.einsum("gqhd,gkhd->ghqk", q, k) / jnp.sqrt(q.shape[-1]).astype(q.dtype)
    # A finite floor rather than -inf keeps empty groups finite in the backward pass.
    logits = jnp.where(key_valid[:, None, None, :], logits, jnp.finfo(logits.dtype).min)
    # Heads-major product, then one transpose: asking XLA:CPU for [G, Q, H, d] directly gave a
    # layout that ran the value product several times slower inside the network.
    # The softmax in float32 (or wider) for bfloat16 inputs too, then the product in v's dtype.
    weights = jax.nn.softmax(logits.astype(jnp.promote_types(logits.dtype, jnp.float32)), axis=-1)
    attended = jnp.einsum("ghqk,gkhd->ghqd", weights.astype(v.dtype), v)
    return attended.transpose(0, 2, 1, 3)


def split_heads(features: jax.Array, num_heads: int) -> jax.Array:
    """[..., C] -> [..., H, C / H]."""
    return features.reshape(*features.shape[:-1], num_heads, -1)


def projections(channels: int) -> tuple[nn.Dense, nn.Dense, nn.Dense, nn.Dense]:
    """The query, key, value (with bias) and output Linears, named for the parameter tree."""
    return tuple(nn.Dense(channels, name=n) for n in ("query", "key", "value", "out"))


class BoxSelfAttention(nn.Module):
    """Each voxel attends to the voxels of its own box."""

    attention_heads: int = 4

    @nn.compact
    def __call__(self, features: jax.Array, partition: BoxPartition) -> jax.Array:
        """features: [cap, C] (padding rows ignored) -> [cap, C]."""
        cap, channels = features.shape
        query, key, value, out = projections(channels)
        q, k, v = (partition.gather(split_heads(layer(features), self.attention_heads))
                   for layer in (query, key, value))
        attended = masked_attention(q, k, v, partition.table < cap)
        return out(partition.scatter(attended).reshape(cap, channels))


class StratifiedSelfAttention(nn.Module):
    """Keys = the voxels of the query's own box plus the pooled cells of its wider window.

    Following the Stratified Transformer, the sparse far keys are a downsampled version of the wider
    window (here the mean feature of each `pool_stride` cell), and one softmax runs over the union.
    """

    attention_heads: int = 4

    @nn.compact
    def __call__(self, features: jax.Array, partition: StratifiedPartition) -> jax.Array:
        """features: [cap, C] -> [cap, C]."""
        cap, channels = features.shape
        boxes, windows = partition.boxes, partition.pooled_windows
        query, key, value, out = projections(channels)

        num_pooled = partition.num_pooled
        total = jax.ops.segment_sum(features, partition.pooled_ids, num_pooled)
        count = jax.ops.segment_sum(jnp.ones((cap, 1), features.dtype), partition.pooled_ids,
                                    num_pooled)
        pooled = total / jnp.maximum(count, 1)

        q, k, v = (boxes.gather(split_heads(layer(features), self.attention_heads))
                   for layer in (query, key, value))
        far_k, far_v = (windows.gather(split_heads(layer(pooled), self.attention_heads))
                        for layer in (key, value))
        window = partition.window_of_box
        far_k, far_v = (a.at[window].get(mode="fill", fill_value=0) for a in (far_k, far_v))
        far_valid = (windows.table < num_pooled).at[window].get(mode="fill", fill_value=False)
        attended = masked_attention(
            q, jnp.concatenate([k, far_k], 1), jnp.concatenate([v, far_v], 1),
            jnp.concatenate([boxes.table < cap, far_valid], 1))
        return out(boxes.scatter(attended).reshape(cap, channels))


class AttentionBlock(nn.Module):
    """Pre-norm transformer block: x + Attn(LN(x)), then x + MLP(LN(x)), MLP = Linear, GELU,
    Linear."""

    attention_heads: int = 4
    stratified: bool = False

    @nn.compact
    def __call__(self, x: SparseVoxels, partition: BoxPartition | StratifiedPartition
                 ) -> SparseVoxels:
        """x: [cap, C] -> [cap, C]; partition: the stage's shared box (or stratified) partition."""
        channels = x.num_channels
        attention = (StratifiedSelfAttention if self.stratified else BoxSelfAttention)(
            self.attention_heads, name="attention")
        f = x.features
        f = f + attention(nn.LayerNorm(LAYER_NORM_EPSILON, name="norm1")(f), partition)
        h = nn.LayerNorm(LAYER_NORM_EPSILON, name="norm2")(f)
        h = nn.Dense(channels, name="mlp2")(nn.gelu(nn.Dense(channels, name="mlp1")(h),
                                                   approximate=False))
        return x.replace(features=jnp.where(x.mask[:, None], f + h, 0))
