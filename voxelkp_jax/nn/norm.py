"""Batch norm over the valid rows of a sparse tensor, exact across replicas."""

from __future__ import annotations

from collections.abc import Callable

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

# PyTorch momentum 0.01 (OpenPCDet backbones) is Flax momentum 0.99; eps as in the released
# backbone.
BN_MOMENTUM = 0.99
BN_EPSILON = 1e-3

# What modules take as their `norm`: MaskedBatchNorm or a functools.partial of it.
NormFactory = Callable[..., nn.Module]


def norm_by_name(default: NormFactory, **by_name: NormFactory) -> NormFactory:
    """A NormFactory building `by_name[name]` for the layers of those names and `default` for the
    rest: for a module with one `norm` whose layers the release builds with different settings
    (the neck: its strided conv's BN is the backbone's, its SubM's PyTorch's default)."""
    def make(*args, name: str | None = None, **kwargs) -> nn.Module:
        return by_name.get(name, default)(*args, name=name, **kwargs)
    return make


def masked_moments(features: jax.Array, mask: jax.Array, axis_name: str | None = None
                   ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Mean and (biased) variance over the valid rows of every replica of `axis_name`.

    features: [n, C]; mask: [n] bool -> (mean [C], var [C], count int32 scalar of valid rows).

    The replicas' sums and valid counts are added (`lax.psum`), so the moments are those of the
    concatenation of all replicas' valid rows, whatever each replica holds. The variance is the
    mean squared deviation from that global mean (two passes: no cancellation of E[x^2] - E[x]^2).
    With no valid row anywhere, both are 0.
    """
    chex.assert_rank(features, 2)
    chex.assert_shape(mask, features.shape[:1])
    weights = mask.astype(features.dtype)[:, None]

    def across_replicas(x):
        return x if axis_name is None else jax.lax.psum(x, axis_name)

    count = across_replicas(jnp.sum(mask.astype(jnp.int32)))
    denominator = jnp.maximum(count, 1).astype(features.dtype)
    mean = across_replicas(jnp.sum(features * weights, axis=0)) / denominator
    var = across_replicas(jnp.sum(jnp.square((features - mean) * weights), axis=0)) / denominator
    return mean, var, count


class MaskedLayerNorm(nn.Module):
    """LayerNorm of each valid row over its channels (scale and bias per channel); padding rows
    stay zero. The same call as MaskedBatchNorm, `(features [n, C], mask [n], train=)`, but no
    statistics across rows: a row's output depends on that row alone, in training as at eval.

    The SSK squeeze's alternative to its batch norm (`model.squeeze_norm`), whose rows are the
    frames of a batch: with 2 frames a batch norm maps each channel to about +-1, which frame is
    larger, and at eval to running statistics of that.
    """

    epsilon: float = 1e-5

    @nn.compact
    def __call__(self, features: jax.Array, mask: jax.Array, *, train: bool = False) -> jax.Array:
        del train  # no statistics to update
        chex.assert_rank(features, 2)
        chex.assert_shape(mask, features.shape[:1])
        channels = features.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (channels,))
        bias = self.param("bias", nn.initializers.zeros, (channels,))
        mean = jnp.mean(features, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(features - mean), axis=-1, keepdims=True)
        out = (features - mean) * jax.lax.rsqrt(var + self.epsilon) * scale + bias
        return jnp.where(mask[:, None], out, 0)


class MaskedBatchNorm(nn.Module):
    """BatchNorm whose statistics come from valid rows only; padding rows stay zero.

    With `axis_name` (pmap / shard_map) the statistics are those of all replicas' valid rows
    together (`masked_moments`): each replica's rows count once, however many it holds. Under
    plain `jit` with a sharded batch no axis name is needed: the array is global. A call without
    any valid row leaves the running statistics unchanged. bfloat16 features: the statistics
    (and the running ones) are float32, the output has the features' dtype.
    """

    momentum: float = BN_MOMENTUM
    epsilon: float = BN_EPSILON
    axis_name: str | None = None

    @nn.compact
    def __call__(self, features: jax.Array, mask: jax.Array, *, train: bool,
                 group: tuple[int, int] | None = None) -> jax.Array:
        """features: [n, C]; mask: [n] bool -> [n, C], zero where mask is False.

        group: (i, g): `features` are channels [i * C, (i + 1) * C) of a norm over g * C channels,
        whose variables hold all g * C (one call per group normalises as one call over all
        would: the statistics are per channel); i may be traced (a loop over the groups).
        """
        # The variables keep the path Flax's nn.BatchNorm gave them (`BatchNorm_0/scale`, ...),
        # so parameter trees and checkpoints are those of earlier versions.
        return _MaskedBatchNormCore(self.momentum, self.epsilon, self.axis_name,
                                    name="BatchNorm_0")(features, jnp.asarray(mask), train=train,
                                                        group=group)


class _MaskedBatchNormCore(nn.Module):
    momentum: float
    epsilon: float
    axis_name: str | None

    @nn.compact
    def __call__(self, features: jax.Array, mask: jax.Array, *, train: bool,
                 group: tuple[int, int] | None) -> jax.Array:
        channels = features.shape[-1]
        index, groups = group or (0, 1)
        width = (groups * channels,)

        def own(values):  # this group's channels
            return jax.lax.dynamic_slice_in_dim(values, index * channels, channels)

        scale = own(self.param("scale", nn.initializers.ones, width))
        bias = own(self.param("bias", nn.initializers.zeros, width))
        running_mean = self.variable("batch_stats", "mean", jnp.zeros, width, jnp.float32)
        running_var = self.variable("batch_stats", "var", jnp.ones, width, jnp.float32)
        if train:
            # float32 statistics of bfloat16 features too (sums over many rows)
            mean, var, count = masked_moments(features.astype(jnp.promote_types(
                features.dtype, jnp.float32)), mask, self.axis_name)
            if not self.is_initializing():
                seen = count > 0
                for running, batch in ((running_mean, mean), (running_var, var)):
                    old = own(running.value)
                    running.value = jax.lax.dynamic_update_slice_in_dim(
                        running.value, jnp.where(seen, self.momentum * old
                                                 + (1 - self.momentum) * batch, old),
                        index * channels, 0)
        else:
            mean, var = own(running_mean.value), own(running_var.value)
        out = (features - mean) * (scale * jax.lax.rsqrt(var + self.epsilon)) + bias
        return jnp.where(mask[:, None], out, 0).astype(features.dtype)
