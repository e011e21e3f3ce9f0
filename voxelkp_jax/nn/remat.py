"""Rematerialisation (`jax.checkpoint`) of the network's parts: `train.remat` (docs/performance.md,
Training memory).

A rematerialised part keeps only its inputs for the backward pass and recomputes its activations
there, so the step holds one part's activations at a time instead of every part's: more compute
(about one more forward), far less memory. "blocks" rematerialises each stage's downsampling conv
and its batch norm, each residual, SSK and attention block, each stage's hybrid MLP branch, the
BEV fusion, the neck and each head apart (`Heads.remat_each`); "stages" each whole stage
(conv1..conv6, with its downsampling conv and neighbour tables) and the same top parts.
"""

from __future__ import annotations

import flax.linen as nn
import jax

REMAT_KINDS = ("none", "blocks", "stages")
# Nothing inside a part is kept, the least memory. The gather-matmul convs keep only their input
# rows and pair schedule already (their custom VJP regathers rows from the schedule), so the saving
# comes from the BN, ReLU, SK and attention activations between them. Saving the Dense outputs
# (`dots_with_no_batch_dims_saveable`) is the alternative to measure on a GPU (not yet measured).
POLICY = jax.checkpoint_policies.nothing_saveable


def checkpointed(enabled: bool, module: nn.Module, *args, in_scan: bool = False, **keywords):
    """`module(*args, **keywords)`, rematerialised when `enabled`.

    args: the arrays (pytrees) the part reads. keywords: closed over rather than traced, so
    Python values such as `train` stay Python values (a traced bool cannot choose a branch); an
    array among them is read as an input all the same. in_scan: the call runs inside an `nn.scan`
    body, where jax.checkpoint's `prevent_cse` barriers are not needed (its documentation) and
    only cost time. The parameters keep the paths they have without rematerialisation.
    """
    if not enabled:
        return module(*args, **keywords)
    return nn.remat(lambda part, *inputs: part(*inputs, **keywords), policy=POLICY,
                    prevent_cse=not in_scan)(module, *args)
