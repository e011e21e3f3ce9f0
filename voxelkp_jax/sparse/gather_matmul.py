"""Convolution over a kernel map, computing only the active (output, input, tap) pairs.

A kernel map [M, K] holds for every output row and tap the input row it reads (or the sentinel N).
On LiDAR frames only about a quarter of the 27 taps of a 3x3x3 kernel find a neighbour, so a dense
per-tap gather + matmul over all M rows wastes most of its work. Instead each tap's active pairs are
compacted and cut into fixed-size chunks of `chunk` pairs that all belong to one tap; a loop runs
over the chunks that exist (a data-dependent trip count, static shapes): gather the chunk's input
rows, multiply by that tap's weight, scatter-add into its output rows. Each tap can hold every row,
so no pair can be lost. The backward pass is the same loop with the roles of input and output
swapped, plus a per-chunk weight-gradient product, written as a custom VJP because loops with a
data-dependent trip count are not reverse-differentiable. A tap known to map every valid row to
itself (the centre of a submanifold kernel) is a plain matmul.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

DEFAULT_CHUNK = 2048
_NO_ROW = np.iinfo(np.int32).max


class _Schedule(NamedTuple):
    """Active pairs of a kernel map, compacted per tap, and the chunks over them.

    Attributes:
      kmap: [M, K] int32, the kernel map.
      out_rows: [T * L] int32; tap t's output rows (ascending) fill [t * L, t * L + count_t), M
        after; L = M rounded up to the chunk size.
      chunk_tap, chunk_start: [T * L / chunk] int32, for chunk i < num_chunks its tap (index into
        `taps`) and its first position in `out_rows`.
      num_chunks: int32 scalar, the chunks that hold pairs.
    """

    kmap: jax.Array
    out_rows: jax.Array
    chunk_tap: jax.Array
    chunk_start: jax.Array
    num_chunks: jax.Array


def _schedule(kmap: jax.Array, num_inputs: int, taps: tuple[int, ...], chunk: int) -> _Schedule:
    m = kmap.shape[0]
    length = -(-m // chunk) * chunk
    active = kmap[:, list(taps)].T < num_inputs                                    # [T, M]
    # associative_scan: XLA CPU's cumsum lowering is about twice as slow here
    position = lax.associative_scan(jnp.add, active.astype(jnp.int32), axis=1) - 1
    # inactive pairs go to one in-bounds trash slot (out-of-bounds drops make the scatter slower)
    trash = len(taps) * length
    flat = jnp.where(active, jnp.arange(len(taps), dtype=jnp.int32)[:, None] * length + position,
                     trash)
    rows = jnp.broadcast_to(jnp.arange(m, dtype=jnp.int32), active.shape)
    out_rows = jnp.full((trash + 1,), m, jnp.int32).at[flat.reshape(-1)].set(
        rows.reshape(-1), mode="promise_in_bounds")[:trash]
    chunks = -(-(position[:, -1] + 1) // chunk)                                    # [T]
    chunk_end = jnp.cumsum(chunks)
    index = jnp.arange(trash // chunk, dtype=jnp.int32)
    tap = jnp.minimum(jnp.searchsorted(chunk_end, index, side="right"), len(taps) - 1)
    start = tap * length + (index - (chunk_end - chunks)[tap]) * chunk
    return _Schedule(kmap, out_rows, tap.astype(jnp.int32), start.astype(jnp.int32), chunk_end[-1])


def _chunk(schedule: _Schedule, i: jax.Array, taps: tuple[int, ...], chunk: int):
    """Chunk i: (tap index into `taps`, output rows [chunk], input rows [chunk]).

    Padding pairs have output row M and input row `_NO_ROW`; gathers fill them with zeros and
    scatters drop them.
    """
    tap = schedule.chunk_tap[i]
    out_rows = lax.dynamic_slice(schedule.out_rows, (schedule.chunk_start[i],), (chunk,))
    num_taps = schedule.kmap.shape[1]
    in_rows = schedule.kmap.reshape(-1).at[out_rows * num_taps + jnp.array(taps)[tap]].get(
        mode="fill", fill_value=_NO_ROW)
    return tap, out_rows, in_rows


def _gather(rows: jax.Array, index: jax.Array) -> jax.Array:
    return rows.at[index].get(mode="fill", fill_value=0)


def _forward(features, weight, schedule, taps, identity_tap, num_outputs, chunk):
    out = jnp.zeros((num_outputs, weight.shape[-1]), jnp.result_type(features, weight))
    if identity_tap is not None:
        out = out + features @ weight[identity_tap]
    tap_weights = weight[jnp.array(taps)]

    def add_chunk(i, out):
        tap, out_rows, in_rows = _chunk(schedule, i, taps, chunk)
        return out.at[out_rows].add(_gather(features, in_rows) @ tap_weights[tap], mode="drop")

    return lax.fori_loop(0, schedule.num_chunks, add_chunk, out)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5, 6))
def _conv(features, weight, schedule, taps, identity_tap, num_outputs, chunk):
    return _forward(features, weight, schedule, taps, identity_tap, num_outputs, chunk)


def _conv_fwd(features, weight, schedule, taps, identity_tap, num_outputs, chunk):
    out = _forward(features, weight, schedule, taps, identity_tap, num_outputs, chunk)
    return out, (features, weight, schedule)


def _conv_bwd(taps, identity_tap, num_outputs, chunk, residuals, grad_out):
    features, weight, schedule = residuals
    d_features = jnp.zeros_like(features)
    d_weight = jnp.zeros_like(weight)
    if identity_tap is not None:
        d_features = d_features + grad_out @ weight[identity_tap].T
        d_weight = d_weight.at[identity_tap].set(features.T @ grad_out)
    tap_index = jnp.array(taps)
    tap_weights = weight[tap_index]

    def add_chunk(i, grads):
        d_features, d_weight = grads
        tap, out_rows, in_rows = _chunk(schedule, i, taps, chunk)
        g = _gather(grad_out, out_rows)
        d_features = d_features.at[in_rows].add(g @ tap_weights[tap].T, mode="drop")
        d_weight = d_weight.at[tap_index[tap]].add(_gather(features, in_rows).T @ g)
        return d_features, d_weight

    d_features, d_weight = lax.fori_loop(0, schedule.num_chunks, add_chunk,
                                         (d_features, d_weight))
    return d_features, d_weight, None


_conv.defvjp(_conv_fwd, _conv_bwd)


def gather_matmul(features: jax.Array, kmap: jax.Array, weight: jax.Array, *,
                  identity_tap: int | None = None, chunk: int = DEFAULT_CHUNK) -> jax.Array:
    """`out[q] = sum_r features[kmap[q, r]] @ weight[r]`, skipping `kmap[q, r] == N`.

    Args:
      features: [N, C_in].
      kmap: [M, K] int32 rows of `features`, N where there is none.
      weight: [K, C_in, C_out].
      identity_tap: a tap with `kmap[q, tap]` = q or N for every q (requires M = N), done as a
        matmul.
      chunk: pairs per chunk (static): larger chunks mean fewer loop steps but more padding per tap.
    Returns:
      [M, C_out]; differentiable w.r.t. features and weight.
    """
    num_inputs, num_taps = features.shape[0], kmap.shape[1]
    if weight.shape[0] != num_taps:
        raise ValueError(f"kernel map has {num_taps} taps, weight {weight.shape[0]}")
    if identity_tap is not None:
        if kmap.shape[0] != num_inputs:
            raise ValueError("an identity tap needs as many output rows as input rows")
        features = jnp.where((kmap[:, identity_tap] < num_inputs)[:, None], features, 0)
    taps = tuple(t for t in range(num_taps) if t != identity_tap)
    if not taps:
        return features @ weight[identity_tap]
    chunk = max(1, min(chunk, kmap.shape[0]))
    schedule = _schedule(kmap, num_inputs, taps, chunk)
    return _conv(features, weight, schedule, taps, identity_tap, kmap.shape[0], chunk)
