"""checkpointed: a rematerialised part gives the gradients of the plain one and, compiled by
XLA:CPU, really keeps only its inputs and index structures (its recomputation is not merged back
into the forward, and does not sort again)."""

import re

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from voxelkp_jax.nn.conv import SparseConv, SubMConv
from voxelkp_jax.nn.remat import checkpointed
from voxelkp_jax.sparse.testing import random_voxels


class Layers(nn.Module):
    """Dense + BatchNorm (batch statistics, updated) + ReLU, three times: [N, C] -> [N, C]."""

    @nn.compact
    def __call__(self, x, *, train: bool):
        for i in range(3):
            x = nn.Dense(x.shape[-1], name=f"dense{i}")(x)
            x = nn.relu(nn.BatchNorm(use_running_average=not train, name=f"bn{i}")(x))
        return x


class TwoParts(nn.Module):
    remat: bool

    @nn.compact
    def __call__(self, x):
        for i in range(2):
            x = checkpointed(self.remat, Layers(name=f"part{i}"), x, train=True)
        return x


def _gradient(remat: bool, x, variables):
    def loss(params):
        y, updates = TwoParts(remat).apply({**variables, "params": params}, x,
                                           mutable=["batch_stats"])
        return jnp.sum(y * y), updates
    return jax.jit(jax.grad(loss, has_aux=True))


def test_remat_gives_the_plain_gradients_and_batch_statistics():
    x = jax.random.normal(jax.random.key(0), (64, 8))
    variables = TwoParts(False).init(jax.random.key(1), x)
    assert jax.tree.structure(TwoParts(True).init(jax.random.key(1), x)) == jax.tree.structure(
        variables)
    (want, want_stats), (got, got_stats) = (_gradient(remat, x, variables)(variables["params"])
                                            for remat in (False, True))
    for a, b in zip(jax.tree.leaves((got, got_stats)), jax.tree.leaves((want, want_stats)),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_xla_keeps_only_the_parts_inputs_for_the_backward():
    # Plain, the gradient keeps each part's nine [N, C] activations; rematerialised, a part's
    # recomputation needs them one part at a time. jax.checkpoint alone needs as much as plain
    # here (XLA:CPU drops its CSE barrier, then merges the recomputation with the forward).
    x = jnp.ones((20_000, 64))
    variables = TwoParts(False).init(jax.random.key(1), x)
    temp = {remat: _gradient(remat, x, variables).lower(variables["params"]).compile()
            .memory_analysis().temp_size_in_bytes for remat in (False, True)}
    assert temp[True] < 0.7 * temp[False], temp


class Scaled(nn.Module):
    """Dense, then scaled by a keyword array; with `drop`, dropout after it."""

    drop: bool = False

    @nn.compact
    def __call__(self, x, *, scale):
        y = nn.Dense(x.shape[-1])(x) * scale
        return nn.Dropout(0.5, deterministic=False)(y) if self.drop else y


class ScaledPart(nn.Module):
    remat: bool
    drop: bool = False

    @nn.compact
    def __call__(self, x, scale):
        return checkpointed(self.remat, Scaled(self.drop), x, scale=scale)


def test_keyword_arrays_are_inputs_of_the_part():
    x, scale = jnp.ones((16, 4)), jnp.linspace(0.5, 2.0, 4)
    params = ScaledPart(False).init(jax.random.key(0), x, scale)["params"]
    want, got = (jax.grad(lambda p, s, remat=remat: jnp.sum(
        ScaledPart(remat).apply({"params": p}, x, s) ** 2), argnums=(0, 1))(params, scale)
        for remat in (False, True))
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6)


def test_a_part_that_draws_random_numbers_is_refused():
    # its recomputation would draw other numbers than its forward: wrong gradients
    x, scale = jnp.ones((16, 4)), jnp.ones(4)
    params = ScaledPart(True, drop=True).init(
        {"params": jax.random.key(0), "dropout": jax.random.key(1)}, x, scale)["params"]
    with pytest.raises(flax.errors.InvalidRngError, match="dropout"):
        jax.grad(lambda p: jnp.sum(ScaledPart(True, drop=True).apply(
            {"params": p}, x, scale, rngs={"dropout": jax.random.key(2)})))(params)


class Downsample(nn.Module):
    """A strided sparse conv and a SubM conv on its output: both build index structures
    (output sites, pair schedules) by sorting and searching."""

    @nn.compact
    def __call__(self, x):
        y, _ = SparseConv(4, 3, 2, 1, out_capacity=64)(x)
        return SubMConv(4)(y)


class DownsamplePart(nn.Module):
    remat: bool

    @nn.compact
    def __call__(self, x):
        return checkpointed(self.remat, Downsample(name="part"), x).features


class SubMScan(nn.Module):
    """Two scanned SubM convs, each building its own neighbour table (a sort) in the body."""

    remat: bool

    @nn.compact
    def __call__(self, x):
        def body(module, x, _):
            y = checkpointed(module.remat, SubMConv(x.num_channels, name="conv"), x,
                             in_scan=True)
            return y.replace(features=jnp.tanh(y.features)), None
        y, _ = nn.scan(body, variable_axes={"params": 0}, split_rngs={"params": True},
                       length=2)(self, x, None)
        return y.features


def _sorts_and_gradients(model_class, x):
    """For remat off and on: the sorts in the compiled gradient of the model's squared output
    and the gradients, with the voxels' coordinates and mask arguments of the jitted function
    (as in training, not constants XLA could fold)."""
    params = model_class(False).init(jax.random.key(0), x)["params"]
    sorts, grads = {}, {}
    for remat in (False, True):
        def loss(params, features, coords, mask, remat=remat):
            y = model_class(remat).apply({"params": params}, x.replace(
                features=features, coords=coords, mask=mask))
            return jnp.sum(y * y)
        compiled = jax.jit(jax.grad(loss, argnums=(0, 1))).lower(
            params, x.features, x.coords, x.mask).compile()
        sorts[remat] = len(re.findall(r"= [^=]* sort\(", compiled.as_text()))
        grads[remat] = compiled(params, x.features, x.coords, x.mask)
    return sorts, grads


@pytest.mark.parametrize("model_class", [DownsamplePart, SubMScan])
def test_a_recomputed_part_keeps_its_index_structures(model_class):
    # The backward pass recomputes the arithmetic only: as many sorts in the compiled gradient
    # as without rematerialisation (before index structures were kept, DownsamplePart's
    # gradient held 6 sorts rematerialised and 3 plain, SubMScan's 2 and 1), and the same
    # gradients; outside a loop (the custom VJP) and inside one (nn.remat under POLICY).
    x = random_voxels(0, spatial_shape=(8, 16, 16), batch_size=1, num_active=60, capacity=80,
                      channels=3 if model_class is DownsamplePart else 4)
    sorts, grads = _sorts_and_gradients(model_class, x)
    assert sorts[False] > 0
    assert sorts[True] == sorts[False], sorts
    for a, b in zip(jax.tree.leaves(grads[True]), jax.tree.leaves(grads[False]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
