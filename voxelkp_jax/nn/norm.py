"""Batch norm over the valid rows of a sparse tensor."""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

# PyTorch momentum 0.01 (OpenPCDet backbones) is Flax momentum 0.99; eps as in the released
# backbone.
BN_MOMENTUM = 0.99
BN_EPSILON = 1e-3

# What modules take as their `norm`: MaskedBatchNorm or a functools.partial of it.
NormFactory = Callable[..., nn.Module]


class MaskedBatchNorm(nn.Module):
    """BatchNorm whose statistics come from valid rows only; padding rows stay zero.

    With `axis_name` the statistics are averaged across that mapped axis (pmap / shard_map devices);
    Flax averages the per-device masked moments with equal weight, so devices holding very different
    numbers of valid rows are not weighted by their counts. Under plain `jit` sharding no axis name
    is needed: the masked mean over the global array is exact.
    """

    momentum: float = BN_MOMENTUM
    epsilon: float = BN_EPSILON
    axis_name: str | None = None

    @nn.compact
    def __call__(self, features: jax.Array, mask: jax.Array, *, train: bool) -> jax.Array:
        """features: [n, C]; mask: [n] bool -> [n, C], zero where mask is False."""
        # With no valid row the masked mean would be 0/0; counting padding row 0 (features 0)
        # instead keeps the statistics finite and leaves every valid output untouched.
        mask = jnp.asarray(mask)
        stats_mask = mask.at[0].set(mask[0] | ~jnp.any(mask))
        out = nn.BatchNorm(use_running_average=not train, momentum=self.momentum,
                           epsilon=self.epsilon, axis_name=self.axis_name)(
                               features, mask=stats_mask[:, None])
        return jnp.where(mask[:, None], out, 0)
