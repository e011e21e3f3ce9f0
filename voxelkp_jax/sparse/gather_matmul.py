"""Convolution over a kernel map, computing only the active (output, input, tap) pairs.

A kernel map [M, K] holds for every output row and tap the input row it reads (or the sentinel N).
On LiDAR frames only about a quarter of the 27 taps of a 3x3x3 kernel find a neighbour, so a dense
per-tap gather + matmul over all M rows wastes most of its work. Instead each tap's active pairs are
compacted and cut into fixed-size chunks of `chunk` pairs that all belong to one tap; a loop runs
over the chunks that exist (a data-dependent trip count, static shapes): gather the chunk's input
rows, multiply by that tap's weight, scatter-add into its output rows. The schedule has room for
every pair the kernel map can hold (M * K), so no pair can be lost. A regular (strided) conv's
pairs come from the input side instead (`reach_gather_matmul` over `neighbors.reach_map`): an
input row reaches few outputs (27 for k5 s2, against 125 taps per output row), so its [N, 27]
arrays and a schedule sized by them replace the [M, 125] kernel map, once a training step's
largest arrays; within a tap they list the pairs in the kernel map's order, so the conv computes
the same bits. The backward pass is the
same loop with the roles of input and output swapped, plus a per-chunk weight-gradient product,
written as a custom VJP because loops with a data-dependent trip count are not
reverse-differentiable. It cuts the same compacted pairs into chunks of its own size (by default
no larger, and smaller on large tensors: `default_chunk`).

A submanifold kernel map is symmetric: tap K - 1 - r holds the pairs of tap r reversed and the
centre tap maps every row to itself. So `symmetric_gather_matmul` schedules only the taps before
the centre and uses each chunk of pairs (q, p) of tap r twice, `out[q] += x[p] @ W[r]` and
`out[p] += x[q] @ W[K - 1 - r]`: half the compaction; the centre is a plain matmul. The two uses
run as two passes over the chunks, so every row adds the centre, then its taps before the centre,
then those after it, in one fixed order: the forward pass and the input gradient do not depend on
where the chunk boundaries fall (the chunk size, or which frames share a tensor).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from voxelkp_jax.sparse.neighbors import ReachMap
from voxelkp_jax.sparse.saved import kept_index

MAX_CHUNK, MAX_BACKWARD_CHUNK, MIN_CHUNK = 8192, 2048, 64
_NO_ROW = np.iinfo(np.int32).max


class _Schedule(NamedTuple):
    """Active pairs of a kernel map, compacted per tap.

    Attributes:
      out_rows: [P] int32; tap t's output rows (ascending) fill [starts[t], starts[t] +
        counts[t]), M in the rest of its region, which ends where tap t + 1's starts. Each region
        is its count rounded up to a multiple of every chunk size that will cut it. P is T * M
        rounded up the same way (room for every pair), or less where the caller knows a bound.
      in_rows: [P] int32, the input row each position's output row reads at its tap;
        `_NO_ROW` where `out_rows` is M.
      counts: [T] int32, the active pairs of each tap.
      starts: [T] int32, the first position of each tap's region.
    """

    out_rows: jax.Array
    in_rows: jax.Array
    counts: jax.Array
    starts: jax.Array


class _Chunks(NamedTuple):
    """The schedule cut into chunks of one size, each within one tap.

    Attributes:
      tap, start: [P / chunk] int32, for chunk i < count its tap (index into the scheduled
        taps) and its first position in the schedule.
      count: int32 scalar, the chunks that hold pairs.
    """

    tap: jax.Array
    start: jax.Array
    count: jax.Array


def default_chunk(rows: int, *, backward: bool = False) -> int:
    """Pairs per chunk for a kernel map of `rows` rows: an eighth of the rows, rounded down to a
    power of two, within [MIN_CHUNK, MAX_CHUNK] (MAX_BACKWARD_CHUNK for the backward pass) and
    at most `rows`.

    Every scheduled tap costs at least one whole chunk, so on a small tensor (the deep stages, a
    small frame) a large chunk is mostly padding: on 2 CPU cores a 3x3x3 SubM forward and backward
    over 1,150 rows takes 1.8 ms with 1024-pair chunks and 0.9 ms with 128. On a dense 85k-voxel
    frame the forward gains from chunks up to 8192 pairs, as each loop step costs more than its
    padding (one A/B run in one process, 3x3x3 64 -> 64 with its table: 0.134 s with 2048, 0.120
    with 4096, 0.113 with 8192; 5x5x5: 0.398 against 0.343 s), but the backward, which adds a weight
    product per chunk, does not (3x3x3 forward+backward the same; 5x5x5 0.60 s with 2048 against
    0.65 with 8192), so it keeps chunks of at most 2048.
    """
    limit = MAX_BACKWARD_CHUNK if backward else MAX_CHUNK
    return min(rows, limit, max(MIN_CHUNK, 1 << max(rows // 8, 1).bit_length() - 1))


def _chunk_sizes(chunk: int | tuple[int, int] | None, rows: int) -> tuple[int, int]:
    """(forward, backward) pairs per chunk from `chunk` (one size for both, a pair, or None for
    the defaults). The forward size must be a multiple of the backward one, so that one schedule
    layout serves both."""
    if chunk is None:
        return max(1, default_chunk(rows)), max(1, default_chunk(rows, backward=True))
    forward, backward = chunk if isinstance(chunk, tuple) else (chunk, chunk)
    if forward % backward:
        raise ValueError(f"the forward chunk ({forward} pairs) must be a multiple of the backward "
                         f"chunk ({backward})")
    # No larger than the rows need: the backward at most the rows, the forward at most the rows
    # rounded up to the backward's multiple (so it stays one).
    backward = max(1, min(backward, rows))
    return max(1, min(forward, -(-rows // backward) * backward)), backward


def _inclusive_count(active: jax.Array, block: int = 64) -> jax.Array:
    """Running count of True down the first axis: [M, T] bool -> [M, T] int32.

    Within blocks of `block` rows the count is a matmul with a triangular matrix of ones, exact
    at any matmul precision (0/1 operands, sums <= block); the block totals are then carried by a
    short cumsum. It runs as fast on XLA:CPU as an associative scan, which is otherwise the
    cheapest prefix sum there, and compiles in a seventh of the time (0.1 s against 0.8 s per
    conv), which adds up over a network's dozens of convs. Counting down the kernel map's own
    layout, not along its transpose, saves a third of the time (0.15 s against 0.21 s for the
    85k x 125 map of a k5 s2 conv on a dense frame).
    """
    m, num_columns = active.shape
    padded = -(-m // block) * block
    blocks = jnp.pad(active.astype(jnp.float32), ((0, padded - m), (0, 0))).reshape(
        padded // block, block, num_columns)
    lower = jnp.tril(jnp.ones((block, block), jnp.float32))
    within = jnp.einsum("ij,bjt->bit", lower, blocks).astype(jnp.int32)
    totals = within[:, -1]
    count = within + (jnp.cumsum(totals, axis=0) - totals)[:, None]
    return count.reshape(padded, num_columns)[:m]


def _schedule_size(num_taps: int, num_outputs: int, chunk: int, max_pairs: int | None) -> int:
    """Positions of a schedule: room for every (output, tap) pair, or for `max_pairs` pairs where
    the caller knows that bound (each tap's region wastes less than a chunk)."""
    size = num_taps * -(-num_outputs // chunk) * chunk
    if max_pairs is None:
        return size
    return min(size, -(-(max_pairs + num_taps * (chunk - 1)) // chunk) * chunk)


def _region_starts(counts: jax.Array, chunk: int) -> jax.Array:
    """[T] first position of each tap's region: its pairs rounded up to whole chunks."""
    regions = -(-counts // chunk) * chunk
    return (jnp.cumsum(regions) - regions).astype(jnp.int32)


def _compact(flat: jax.Array, out_rows: jax.Array, in_rows: jax.Array, counts: jax.Array,
             starts: jax.Array, size: int, num_outputs: int) -> _Schedule:
    """Scatters each pair's output and input row to its position `flat` (arrays of one shape;
    `size` for inactive pairs: one in-bounds trash slot, as out-of-bounds drops make the
    scatter slower)."""
    flat = flat.reshape(-1)

    def compacted(values, fill):
        return jnp.full((size + 1,), fill, jnp.int32).at[flat].set(
            values.reshape(-1), mode="promise_in_bounds")[:size]

    return kept_index(_Schedule(compacted(out_rows, num_outputs), compacted(in_rows, _NO_ROW),
                                counts.astype(jnp.int32), starts))


def _schedule(kmap: jax.Array, num_inputs: int, taps: tuple[int, ...], chunk: int) -> _Schedule:
    """The schedule of `kmap`'s first len(taps) columns, laid out for chunks dividing `chunk`."""
    m, num_taps = kmap.shape[0], len(taps)
    # taps is always a leading range of columns: a slice, where a list index would be a gather
    active = kmap[:, :num_taps] < num_inputs                                       # [M, T]
    position = _inclusive_count(active) - 1
    counts = position[-1] + 1
    starts = _region_starts(counts, chunk)
    size = _schedule_size(num_taps, m, chunk, None)
    rows = jnp.broadcast_to(jnp.arange(m, dtype=jnp.int32)[:, None], active.shape)
    # One scatter of the input rows here, rather than a gather from the kernel map per chunk in
    # both passes of the forward and the backward (7 ms of gathers against a 2 ms scatter, in
    # the profile of a forward on an 85k-row dense frame).
    return _compact(jnp.where(active, starts + position, size), rows, kmap[:, :num_taps], counts,
                    starts, size, m)


def _reach_schedule(reach: ReachMap, taps: np.ndarray, num_taps: int, num_outputs: int,
                    chunk: int) -> _Schedule:
    """The schedule of a regular sparse conv's pairs given from the input side (`ReachMap`):
    the same pairs in the same order as `_schedule` of the conv's kernel map (within a tap by
    output row), built from [N, J] arrays instead of [M, K]. `taps`: `reach_taps`, [G, J], each
    of the K taps once."""
    num_inputs, num_steps = reach.out_rows.shape
    classes, steps = np.nonzero(taps >= 0)
    by_tap = np.argsort(taps[classes, steps])
    if not np.array_equal(taps[classes, steps][by_tap], np.arange(num_taps)):
        raise ValueError(f"reach taps {taps.tolist()} must hold each of the {num_taps} taps once")
    out_rows = reach.out_rows[reach.order]                  # [N, J], by class, then by key
    active = out_rows < num_outputs
    count = _inclusive_count(active)
    # each class's pairs per step before its first row, [G + 1, J]
    before = jnp.concatenate([jnp.zeros((1, num_steps), jnp.int32), count])[reach.class_start]
    counts = (before[1:] - before[:-1])[classes[by_tap], steps[by_tap]]              # [K]
    starts = _region_starts(counts, chunk)
    size = _schedule_size(num_taps, num_outputs, chunk, num_inputs * num_steps)
    row_class = jnp.searchsorted(reach.class_start, jnp.arange(num_inputs), side="right") - 1
    tap = jnp.maximum(jnp.asarray(taps)[row_class], 0)                             # [N, J]
    position = starts[tap] + count - 1 - before[row_class]
    in_rows = jnp.broadcast_to(reach.order[:, None], active.shape)
    return _compact(jnp.where(active, position, size), out_rows, in_rows, counts, starts, size,
                    num_outputs)


def _chunks(schedule: _Schedule, chunk: int) -> _Chunks:
    num_taps = schedule.counts.shape[0]
    chunks = -(-schedule.counts // chunk)                                          # [T]
    chunk_end = jnp.cumsum(chunks)
    index = jnp.arange(schedule.out_rows.shape[0] // chunk, dtype=jnp.int32)
    tap = jnp.minimum(jnp.searchsorted(chunk_end, index, side="right"), num_taps - 1)
    start = schedule.starts[tap] + (index - (chunk_end - chunks)[tap]) * chunk
    return _Chunks(tap.astype(jnp.int32), start.astype(jnp.int32), chunk_end[-1])


def _chunk(schedule: _Schedule, chunks: _Chunks, i: jax.Array, chunk: int):
    """Chunk i: (tap index into the scheduled taps, output rows [chunk], input rows [chunk]).

    Padding pairs have output row M and input row `_NO_ROW`; gathers fill them with zeros and
    scatters drop them.
    """
    start = (chunks.start[i],)
    return (chunks.tap[i], lax.dynamic_slice(schedule.out_rows, start, (chunk,)),
            lax.dynamic_slice(schedule.in_rows, start, (chunk,)))


def _gather(rows: jax.Array, index: jax.Array) -> jax.Array:
    """rows [N, C] at index [P] (N or more: a padding pair) -> [P, C], zero at padding pairs.

    The product with the 0/1 mask changes no value (the select already zeroed those rows, so
    non-finite features cannot leak into the weight gradient through it), but it makes XLA:CPU
    emit the gather as an arithmetic loop fusion: feeding a matmul, that runs about twice as fast
    as a fusion whose root is the gather or a select (2048 x 64 rows: 0.17 against 0.32 ms).
    """
    valid = (index < rows.shape[0])[:, None]
    picked = jnp.where(valid, rows.at[index].get(mode="clip"), 0)
    return picked * valid.astype(rows.dtype)


def _product(a: jax.Array, b: jax.Array) -> jax.Array:
    """a @ b accumulated in float32 (or wider): with bfloat16 operands the products and the sums
    over taps and chunks stay float32 until the caller's final cast."""
    return jnp.matmul(a, b, preferred_element_type=jnp.promote_types(a.dtype, jnp.float32))


def _tap_weights(weight, taps, mirrored):
    """Weights of the scheduled taps [T, C_in, C_out], and of their mirrored taps (or None)."""
    index = np.array(taps)
    return weight[index], weight[weight.shape[0] - 1 - index] if mirrored else None


def _forward(features, weight, schedule, taps, mirrored, num_outputs, chunk):
    tap_weights, mirror_weights = _tap_weights(weight, taps, mirrored)
    chunks = _chunks(schedule, chunk)

    def over_chunks(out, weights, reversed_pairs):
        """Adds every chunk's products into `out`; with `reversed_pairs`, each pair's mirrored use
        (the input row receives the output row's features)."""
        def add_chunk(i, out):
            tap, out_rows, in_rows = _chunk(schedule, chunks, i, chunk)
            to, source = (in_rows, out_rows) if reversed_pairs else (out_rows, in_rows)
            return out.at[to].add(_product(_gather(features, source), weights[tap]),
                                  mode="drop")
        return lax.fori_loop(0, chunks.count, add_chunk, out)

    if mirrored:
        out = _product(features, weight[weight.shape[0] // 2])
    else:
        out = jnp.zeros((num_outputs, weight.shape[-1]),
                        jnp.promote_types(jnp.result_type(features, weight), jnp.float32))
    out = over_chunks(out, tap_weights, False)
    out = over_chunks(out, mirror_weights, True) if mirrored else out
    return out.astype(jnp.result_type(features, weight))


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5, 6))
def _conv(features, weight, schedule, taps, mirrored, num_outputs, chunk_sizes):
    """chunk_sizes: (forward, backward) pairs per chunk."""
    return _forward(features, weight, schedule, taps, mirrored, num_outputs, chunk_sizes[0])


def _conv_fwd(features, weight, schedule, taps, mirrored, num_outputs, chunk_sizes):
    out = _forward(features, weight, schedule, taps, mirrored, num_outputs, chunk_sizes[0])
    return out, (features, weight, schedule)


def _conv_bwd(taps, mirrored, num_outputs, chunk_sizes, residuals, grad_out):
    features, weight, schedule = residuals
    tap_index = jnp.array(taps)
    tap_weights, mirror_weights = _tap_weights(weight, taps, mirrored)
    chunk = chunk_sizes[1]
    chunks = _chunks(schedule, chunk)  # the same layout, cut no coarser (`default_chunk`)

    def over_chunks(grads, weights, weight_index, reversed_pairs):
        """The input and weight gradients of `_forward`'s `over_chunks` with the same arguments,
        added into `grads`."""
        def add_chunk(i, grads):
            d_features, d_weight = grads
            tap, out_rows, in_rows = _chunk(schedule, chunks, i, chunk)
            to, source = (in_rows, out_rows) if reversed_pairs else (out_rows, in_rows)
            g = _gather(grad_out, to)
            d_features = d_features.at[source].add(_product(g, weights[tap].T), mode="drop")
            return d_features, d_weight.at[weight_index[tap]].add(
                _product(_gather(features, source).T, g))
        return lax.fori_loop(0, chunks.count, add_chunk, grads)

    # accumulated in float32 (`_product`), returned in the primals' dtypes
    d_weight = jnp.zeros(weight.shape, jnp.promote_types(weight.dtype, jnp.float32))
    if mirrored:
        centre = weight.shape[0] // 2
        d_features = _product(grad_out, weight[centre].T)
        d_weight = d_weight.at[centre].set(_product(features.T, grad_out))
    else:
        d_features = jnp.zeros(features.shape, jnp.promote_types(features.dtype, jnp.float32))
    grads = over_chunks((d_features, d_weight), tap_weights, tap_index, False)
    if mirrored:
        grads = over_chunks(grads, mirror_weights, weight.shape[0] - 1 - tap_index, True)
    return grads[0].astype(features.dtype), grads[1].astype(weight.dtype), None


_conv.defvjp(_conv_fwd, _conv_bwd)


def gather_matmul(features: jax.Array, kmap: jax.Array, weight: jax.Array, *,
                  chunk: int | tuple[int, int] | None = None) -> jax.Array:
    """`out[q] = sum_r features[kmap[q, r]] @ weight[r]`, skipping `kmap[q, r] == N`: over any
    kernel map (the library's own convs use the symmetric and the input-side forms below).

    Args:
      features: [N, C_in].
      kmap: [M, K] int32 rows of `features`, N where there is none.
      weight: [K, C_in, C_out].
      chunk: pairs per chunk, or (forward, backward) pairs per chunk, the forward a multiple of
        the backward (static; default `default_chunk(M)` and `default_chunk(M, backward=True)`):
        larger chunks mean fewer loop steps but more padding per tap.
    Returns:
      [M, C_out] in the operands' dtype, accumulated in float32 (bfloat16 operands too);
      differentiable w.r.t. features and weight.
    """
    num_taps = kmap.shape[1]
    if weight.shape[0] != num_taps:
        raise ValueError(f"kernel map has {num_taps} taps, weight {weight.shape[0]}")
    chunk_sizes = _chunk_sizes(chunk, kmap.shape[0])
    taps = tuple(range(num_taps))
    schedule = _schedule(kmap, features.shape[0], taps, chunk_sizes[0])
    return _conv(features, weight, schedule, taps, False, kmap.shape[0], chunk_sizes)


def reach_gather_matmul(features: jax.Array, reach: ReachMap, weight: jax.Array, *,
                        num_outputs: int, taps: np.ndarray,
                        chunk: int | tuple[int, int] | None = None) -> jax.Array:
    """`gather_matmul` over a regular sparse conv's pairs given from the input side.

    Args:
      features: [N, C_in].
      reach: `neighbors.reach_map` of the conv, out_rows [N, J] (M where none).
      weight: [K, C_in, C_out].
      num_outputs: M, the output rows (static).
      taps: [G, J] `neighbors.reach_taps` of the conv's geometry (static).
      chunk: as for `gather_matmul`, the default from the M output rows.
    Returns:
      [M, C_out] as `gather_matmul` of the conv's kernel map returns it (the same pairs in the
      same order: the same bits); differentiable w.r.t. features and weight.
    """
    num_taps = weight.shape[0]
    chunk_sizes = _chunk_sizes(chunk, num_outputs)
    schedule = _reach_schedule(reach, np.asarray(taps), num_taps, num_outputs, chunk_sizes[0])
    return _conv(features, weight, schedule, tuple(range(num_taps)), False, num_outputs,
                 chunk_sizes)


def symmetric_gather_matmul(features: jax.Array, mask: jax.Array, half_kmap: jax.Array,
                            weight: jax.Array, *, chunk: int | tuple[int, int] | None = None
                            ) -> jax.Array:
    """`gather_matmul` over a submanifold kernel map given by its taps before the centre.

    Args:
      features: [N, C_in].
      mask: [N] bool, the rows the centre tap maps to themselves (the others read as zero).
      half_kmap: [N, K // 2] int32, `half_neighbor_table`: rows of `features`, N where there is
        none; tap K - 1 - r is taken to hold tap r's pairs reversed.
      weight: [K, C_in, C_out], K odd.
      chunk: pairs per chunk, or (forward, backward) pairs per chunk (static; default as for
        `gather_matmul`, with N rows).
    Returns:
      [N, C_out] in the operands' dtype, accumulated in float32; differentiable w.r.t. features
      and weight.
    """
    num_inputs, num_half = half_kmap.shape
    if weight.shape[0] != 2 * num_half + 1:
        raise ValueError(f"half kernel map has {num_half} taps, weight {weight.shape[0]} (expected "
                         f"{2 * num_half + 1})")
    if features.shape[0] != num_inputs:
        raise ValueError(f"half kernel map has {num_inputs} rows, features {features.shape[0]}")
    features = jnp.where(mask[:, None], features, 0)
    if not num_half:
        return features @ weight[0]
    chunk_sizes = _chunk_sizes(chunk, num_inputs)
    taps = tuple(range(num_half))
    schedule = _schedule(half_kmap, num_inputs, taps, chunk_sizes[0])
    return _conv(features, weight, schedule, taps, True, num_inputs, chunk_sizes)
