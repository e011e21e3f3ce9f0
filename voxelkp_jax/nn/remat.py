"""Rematerialisation of the network's parts: `train.remat` (docs/performance.md, Training memory).

A rematerialised part keeps only its inputs and its index structures (`sparse.saved`: output sites,
pair schedules, partitions, which cost sorts to make) for the backward pass and recomputes its
float activations there, so the step holds one part's activations at a time instead of every
part's: more compute (about one more forward of the arithmetic), far less memory. "blocks"
rematerialises each stage's downsampling conv and its batch norm, each residual, SSK and attention
block, each stage's hybrid MLP branch, the BEV fusion, the neck and each head apart
(`Heads.remat_each`); "stages" each whole stage (conv1..conv6, with its downsampling conv and
neighbour tables) and the same top parts. Parts inside a loop (a stage's blocks, the heads) are
`jax.checkpoint`; the others recompute from the output cotangent (`checkpointed`).
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax.core import lift

from voxelkp_jax.sparse.saved import INDEX_NAME

REMAT_KINDS = ("none", "blocks", "stages")
# What a part keeps beside its inputs: the sparse operators' index structures (`sparse.saved`:
# output sites, pair schedules, partitions), whose sorts and searches would otherwise be redone in
# the backward pass, and no float activation. The gather-matmul convs keep only their input rows
# and pair schedule already (their custom VJP regathers rows from the schedule), so the saving
# comes from the BN, ReLU, SK and attention activations between them. Saving the Dense outputs
# too (`dots_with_no_batch_dims_saveable`) is the alternative to measure on a GPU (not yet
# measured).
POLICY = jax.checkpoint_policies.save_only_these_names(INDEX_NAME)


def _through_cotangent(kept, cotangent):
    """`kept` (a pytree: what a part's backward pass reads) unchanged in value, each array
    computed from a zero that XLA cannot see is one: the first element of each floating
    cotangent, NaN-tested, or-ed and shifted out (0 >> 31 or 1 >> 31). Integer and boolean
    arrays get the same zero; keys, float0 and complex arrays pass as they are (nothing in the
    network is complex; such an array could be merged with the forward pass again).

    Where every cotangent is a constant (a part whose outputs are all unused, or summed straight
    into the loss), XLA folds the zero and may merge the recomputation with the forward again:
    the gradients stay right, only the memory saving is lost.
    """
    floats = [c for c in jax.tree.leaves(cotangent)
              if jnp.issubdtype(c.dtype, jnp.floating) and c.size]
    if not floats:
        return kept
    zero = functools.reduce(jnp.logical_or, [jnp.isnan(c.ravel()[0]) for c in floats]).astype(
        jnp.int32) >> 31

    def through(a):
        if not isinstance(a, jax.Array) or jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            return a
        if jnp.issubdtype(a.dtype, jnp.floating):
            return a - zero.astype(a.dtype)        # x - (+0) keeps every value, -0 included
        if a.dtype == jnp.bool_:
            return a | (zero != 0)
        if jnp.issubdtype(a.dtype, jnp.integer):
            return a + zero.astype(a.dtype)
        return a
    return jax.tree.map(through, kept)


def _recomputed_from_cotangent(fn):
    """`fn` differentiable with only its inputs and index structures (`POLICY`) kept for the
    backward pass, which recomputes the rest from those read through the output cotangent
    (`_through_cotangent`).

    jax.checkpoint keeps the recomputation apart from the forward pass with an optimization
    barrier, which XLA:CPU removes before a later CSE pass; that pass then merges the
    recomputation with the forward pass, whose activations live on into the backward pass (a
    part of 3 Dense + BN + ReLU layers on [200k, 128] rows, rematerialised twice in a gradient,
    needs 1,758 MiB of temporaries under jax.checkpoint, as without it, and 977 MiB this way).
    A recomputation that depends on the cotangent cannot be merged, on any backend. The forward
    pass is jax.checkpoint's with `POLICY`, and the VJP function `jax.vjp` returns (a pytree whose
    leaves are the inputs and index structures it keeps) is the residual; the backward pass reads
    those leaves through the cotangent and calls it.
    """
    kept = jax.checkpoint(fn, policy=POLICY, prevent_cse=False)

    @jax.custom_vjp
    def part(*args):
        return fn(*args)

    def forward(*args):
        return jax.vjp(kept, *args)

    def backward(vjp, cotangent):
        return _through_cotangent(vjp, cotangent)(cotangent)

    part.defvjp(forward, backward)
    return part


def _lifted_recomputed(fn):
    """`_recomputed_from_cotangent` lifted over a Flax scope function (as `lift.checkpoint`
    lifts jax.checkpoint): every variable collection in and out. No rngs: a recomputation traced
    after the forward would draw other random numbers than the forward drew (Flax's rng counters
    have moved on), so a part that draws any fails to find its rng instead of training wrong."""
    def inner(scope_fn, repack_fn, variable_groups, rng_groups, *args):
        def pure(variable_groups, rng_groups, *args):
            scope = scope_fn(variable_groups, rng_groups)
            return fn(scope, *args), repack_fn(scope)
        return _recomputed_from_cotangent(pure)(variable_groups, rng_groups, *args)
    return lift.pack(inner, (True,), (True,), (False,), name="remat")


def _holds_arrays(value) -> bool:
    return any(isinstance(leaf, jax.Array) for leaf in jax.tree.leaves(value))


def checkpointed(enabled: bool, module: nn.Module, *args, in_scan: bool = False, **keywords):
    """`module(*args, **keywords)`, rematerialised when `enabled`.

    args: the arrays (pytrees) the part reads. keywords: Python values (such as `train`) stay Python
    values (a traced bool cannot choose a branch); those holding arrays are passed in as inputs like
    `args`. in_scan: the call runs inside an `nn.scan` body, whose backward loop XLA cannot merge
    with the forward loop: jax.checkpoint without its CSE barriers (its documentation). Elsewhere
    the part is recomputed from its inputs and kept index structures read through the output
    cotangent (`_recomputed_from_cotangent`), which XLA:CPU cannot merge with the forward pass as it
    merges jax.checkpoint's; such a part supports reverse-mode differentiation only (no `jax.jvp`)
    and no random numbers. At init nothing is differentiated and the part is called as it is. The
    parameters keep the paths they have without rematerialisation.
    """
    if not enabled or (not in_scan and module.parent.is_initializing()):
        return module(*args, **keywords)
    names = [name for name, value in keywords.items() if _holds_arrays(value)]
    fixed = {name: value for name, value in keywords.items() if name not in names}

    def call(part, *inputs):
        given = inputs[:len(args)]
        return part(*given, **fixed, **dict(zip(names, inputs[len(args):], strict=True)))

    inputs = (*args, *(keywords[name] for name in names))
    if in_scan:
        return nn.remat(call, policy=POLICY, prevent_cse=False)(module, *inputs)
    return nn.transforms.lift_transform(_lifted_recomputed, call)(module, *inputs)
