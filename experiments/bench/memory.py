"""Memory as the benchmarks report it: what a compiled program needs, what the device has, the
peak after running, and what a train step keeps for its backward pass, by network part."""

import functools
import os
import re
import resource

import jax
import jax.extend
import numpy as np

from voxelkp_jax import build
from voxelkp_jax.nn.remat import REMAT_KINDS
from voxelkp_jax.train.state import create_train_state
from voxelkp_jax.train.step import train_loss


def peak_memory() -> tuple[float, str]:
    """(peak bytes, source): the device allocator's peak when it reports one, else host peak RSS."""
    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in stats:
        return float(stats["peak_bytes_in_use"]), f"{jax.devices()[0].platform} peak_bytes_in_use"
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0, "host peak RSS (process)"


def compiled_memory(compiled: jax.stages.Compiled) -> dict[str, int]:
    """XLA's buffer assignment of a compiled program: its argument, output and temporary bytes and
    "needed", the bytes live while it runs (arguments + outputs - donated aliases + temporaries;
    on XLA:CPU the temporaries are one allocation, made when the program starts)."""
    stats = compiled.memory_analysis()
    sizes = {name: int(getattr(stats, f"{name}_size_in_bytes"))
             for name in ("argument", "output", "alias", "temp")}
    sizes["needed"] = sizes["argument"] + sizes["output"] - sizes["alias"] + sizes["temp"]
    return sizes


def available_memory() -> tuple[int, str]:
    """(bytes, source): the device allocator's limit when it reports one, else the host memory
    the kernel counts as available now."""
    stats = jax.devices()[0].memory_stats() or {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"]), f"{jax.devices()[0].platform} bytes_limit"
    try:
        with open("/proc/meminfo") as meminfo:  # Linux: free memory plus reclaimable caches
            kib = next(int(line.split()[1]) for line in meminfo if line.startswith("MemAvailable"))
        return kib * 1024, "host MemAvailable"
    except (OSError, StopIteration):
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "host free memory"


_TRANSFORMED = "jvp("


def _component(name_stack: str, depth: int) -> str:
    """The module path of an operation's name stack, `depth` scopes deep, without the
    transformations around it: "jvp(VoxelKP)/conv3/blocks" -> "VoxelKP/conv3" at depth 2."""
    scopes = [re.sub(r"^(?:\w+\()+|\)+$|\.<lambda>$", "", scope)
              for scope in name_stack.split("/")]
    return "/".join(s for s in scopes[:depth] if s)


def saved_for_backward(fn, *args, depth: int = 2) -> dict[str, int]:
    """{component: bytes} of the arrays `jax.vjp(fn, *args)` keeps for the backward pass (its
    residuals; a `jax.checkpoint`ed part keeps only its inputs), each attributed to the module path
    (`depth` name scopes; Flax modules open one scope each) of the operation that made it, found
    by tracing, not compiling. args may be `jax.ShapeDtypeStruct`s. Residuals that are `args`
    themselves count under "arguments", those made outside any scope under "(top level)"."""
    closed = jax.make_jaxpr(lambda *a: jax.tree.leaves(jax.vjp(fn, *a)[1]))(*args)
    jaxpr = closed.jaxpr
    # Every operation of the differentiated function carries the jvp transformation in its name
    # stack, except those JAX hoists out of a scan body (loop-invariant residuals): they keep the
    # body's stack, relative to the scan, and come just before it, so they take the stack of the
    # next operation that has a whole one.
    stacks, following = {}, ""
    for eqn in reversed(jaxpr.eqns):
        stack = str(eqn.source_info.name_stack)
        if stack.startswith(_TRANSFORMED):
            following = stack
        for var in eqn.outvars:
            stacks[var] = following
    inputs = set(jaxpr.invars)
    sizes: dict[str, int] = {}
    counted = set()
    for var in jaxpr.outvars:  # an array the backward reads twice is kept once
        if isinstance(var, jax.extend.core.Literal) or var in counted:
            continue
        counted.add(var)
        if var in inputs:
            where = "arguments"
        elif var in stacks:
            where = _component(stacks[var], depth) or "(top level)"
        else:
            where = "constants"
        nbytes = int(np.prod(var.aval.shape, dtype=np.int64)) * var.aval.dtype.itemsize
        sizes[where] = sizes.get(where, 0) + nbytes
    return sizes


def _bytes(tree) -> int:
    return sum(int(np.prod(x.shape, dtype=np.int64)) * x.dtype.itemsize
               for x in jax.tree.leaves(tree))


def memory_by_component(config, batch, remats: tuple[str, ...] = REMAT_KINDS) -> dict:
    """Where the step's memory goes, by kind and, for what the backward keeps, by component:
    "parameters", "optimizer_state", "batch_stats" and "batch" bytes, and "saved" {remat setting:
    {component: bytes}} (`saved_for_backward` of the loss's gradient: the stem's conv_input,
    conv1..conv6, bev, neck, heads; "(top level)" the network's own neighbour table, targets and
    losses; "arguments" the parameters and batch themselves), traced for an abstract state, not
    compiled. What XLA's temporaries hold beyond the saved arrays is the backward's working memory
    (gathered rows, gradients in flight, recomputed parts)."""
    grid = build.head_grid(config)
    saved, state = {}, None
    for remat in remats:
        variant = config.copy_and_resolve_references()
        variant.train.remat = remat
        driver = build.train_driver(variant, kind="jit", batch_size=batch.batch_size,
                                    devices=jax.devices()[:1])
        state = jax.eval_shape(lambda d=driver: create_train_state(
            d.model, d.optimizer, jax.tree.map(lambda x: x[:1], batch), jax.random.key(0)))
        loss = functools.partial(train_loss, model=driver.model, grid=grid,
                                 loss_config=variant.loss,
                                 compute_dtype=variant.train.compute_dtype)
        saved[remat] = saved_for_backward(
            lambda params, stats, b, loss=loss: loss(params, stats, b)[0],
            state.params, state.batch_stats, batch)
    # The state is the same under every setting (rematerialisation keeps the parameter paths).
    return dict(parameters=_bytes(state.params), optimizer_state=_bytes(state.opt_state),
                batch_stats=_bytes(state.batch_stats), batch=_bytes(batch), saved=saved)
