"""Useful FLOP of a model's forward on a frame: a count from its active work, not from its shapes.

Every sparse conv contributes its active (output, input, tap) pairs x C_in x C_out x 2, every
`nn.Dense` its rows that hold a non-zero input x in x out x 2 (padding rows are zero by contract),
so capacity headroom and empty kernel taps count as nothing. Attention's query-key and
weights-value products (einsums, not layers) and the elementwise work are not counted: the count
is a lower bound of the arithmetic the model needs. The counts are gathered by intercepting the
layers' calls (`flax.linen.intercept_methods`) and reporting each from the device with
`jax.debug.callback`, so layers inside `nn.scan` count once per pass.
"""

from __future__ import annotations

import collections
import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from voxelkp_jax import sparse
from voxelkp_jax.nn.conv import SparseConv, SubMConv
from voxelkp_jax.sparse.neighbors import as_tuple, kernel_map


def _subm_pairs(module: SubMConv, x: sparse.SparseVoxels, neighbors) -> jax.Array:
    table = sparse.neighbor_table(x, module.kernel_size) if neighbors is None else neighbors
    return jnp.sum(table < x.capacity)


def _strided_pairs(module: SparseConv, x: sparse.SparseVoxels, out: sparse.SparseVoxels
                   ) -> jax.Array:
    dims = x.num_dims
    geometry = dict(kernel_size=as_tuple(module.kernel_size, dims, "kernel_size"),
                    stride=as_tuple(module.strides, dims, "stride"),
                    padding=as_tuple(module.padding, dims, "padding"), dilation=(1,) * dims)
    return jnp.sum(kernel_map(x, out.coords, out.mask, **geometry) < x.capacity)


def _layer_flops(module, args, kwargs, result) -> jax.Array | None:
    """Useful FLOP of one layer call (an int32/float scalar), None for layers not counted."""
    if isinstance(module, SubMConv):
        x = args[0]
        neighbors = args[1] if len(args) > 1 else kwargs.get("neighbors")
        return 2.0 * _subm_pairs(module, x, neighbors) * x.num_channels * module.features
    if isinstance(module, SparseConv):
        x = args[0]
        return 2.0 * _strided_pairs(module, x, result[0]) * x.num_channels * module.features
    if isinstance(module, nn.Dense):
        inputs = args[0]
        rows = jnp.sum(jnp.any(inputs != 0, axis=-1))
        return 2.0 * rows * inputs.shape[-1] * module.features
    return None


def useful_flops(apply_fn, *args, **kwargs) -> dict[tuple[str, ...], float]:
    """Runs `apply_fn(*args, **kwargs)` (a `model.apply`) jitted once and returns the useful FLOP
    per layer path (summed over `nn.scan` passes)."""
    totals: dict[tuple[str, ...], float] = collections.defaultdict(float)

    def record(path, flops):
        totals[path] += float(flops)

    def interceptor(next_fun, call_args, call_kwargs, context):
        result = next_fun(*call_args, **call_kwargs)
        if context.method_name == "__call__":
            flops = _layer_flops(context.module, call_args, call_kwargs, result)
            if flops is not None:
                jax.debug.callback(functools.partial(record, tuple(context.module.path)), flops)
        return result

    def counted(*args):
        with nn.intercept_methods(interceptor):
            return apply_fn(*args, **kwargs)

    jax.block_until_ready(jax.jit(counted)(*args))
    jax.effects_barrier()
    return dict(totals)


def flops_by_component(per_layer: dict[tuple[str, ...], float],
                       components: dict[str, tuple[str, ...]]) -> dict[str, float]:
    """Sums per-layer FLOP into components (name -> top-level module names), plus "total"."""
    owner = {part: name for name, parts in components.items() for part in parts}
    result = {name: 0.0 for name in components}
    for path, flops in per_layer.items():
        name = owner.get(path[0] if path else "", "other")
        result[name] = result.get(name, 0.0) + flops
    result["total"] = math.fsum(per_layer.values())
    return result
