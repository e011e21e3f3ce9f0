"""Memory as the benchmarks report it: what a compiled program needs, what the device has, the
peak after running, and what a train step keeps for its backward pass, by network part."""

import functools
import os
import re
import resource
from pathlib import Path

import jax
import jax.extend
import jax.numpy as jnp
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
# Around a scope: the transformations ("jvp(", "transpose(" and their closing brackets), then the
# function a Flax transform lifted (".<lambda>", ".call", "._one_at_a_time" after the module,
# also inside a transformation: "jvp(conv3.call)").
_TRANSFORMS = re.compile(r"^(?:\w+\()+|\)+$")
_LIFTED = re.compile(r"\.[\w<>]+$")


def _scope(name: str) -> str:
    """A name stack's scope without what wraps it: "jvp(conv3.call)" -> "conv3"."""
    return _LIFTED.sub("", _TRANSFORMS.sub("", name))


def _component(name_stack: str, depth: int) -> str:
    """The module path of an operation's name stack, `depth` scopes deep, without the
    transformations around it: "jvp(VoxelKP)/conv3/blocks" -> "VoxelKP/conv3" at depth 2."""
    scopes = [_scope(scope) for scope in name_stack.split("/")]
    return "/".join(s for s in scopes[:depth] if s)


def saved_for_backward(fn, *args, depth: int = 2) -> dict[str, int]:
    """{component: bytes} of the arrays `jax.vjp(fn, *args)` keeps for the backward pass (its
    residuals; a rematerialised part keeps only its inputs and index structures), each
    attributed to the module path (`depth` name scopes; Flax modules open one scope each) of the
    operation that made it, found by tracing, not compiling. args may be `jax.ShapeDtypeStruct`s.
    Residuals that are `args` themselves count under "arguments", those made outside any scope
    under "(top level)"; integer and boolean ones (coordinates, masks, the index structures of
    `sparse.saved`) under "COMPONENT (index)", apart from the component's float activations."""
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
            if not jnp.issubdtype(var.aval.dtype, jnp.floating):
                where += " (index)"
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


def dump_flags(folder: str | os.PathLike, module: str = "traced_step") -> str:
    """XLA_FLAGS that make XLA write the optimized HLO and its buffer live ranges of the modules
    named `jit_<module>` into `folder` (read by `peak_by_component`). They act only when set
    before JAX starts its backend."""
    return f"--xla_dump_to={folder} --xla_dump_hlo_module_re=.*jit_{module}.*"


_LIVE_AT_PEAK = re.compile(r"Live ranges at (\d+) \(peak\):\n(.*?)(?:\n\S|\n\s*Stack trace|\Z)",
                           re.S)
_LIVE_BUFFER = re.compile(r"^\s+(%?[\w.\-]+)\{[^}]*\}: (\d+) bytes", re.M)
_DEFINITION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (.*)$", re.M)
_OP_NAME = re.compile(r'op_name="([^"]*)"')


def _instruction(text: str) -> tuple[str, str, str]:
    """An HLO instruction's text after "name = " -> (opcode, operands, the rest)."""
    depth = 0
    # the result type ends at the first space outside parentheses (a tuple type holds spaces)
    ends = (i for i, char in enumerate(text)
            if (depth := depth + (char == "(") - (char == ")")) == 0 and char in " )")
    opcode, _, rest = text[next(ends, len(text)) + 1:].lstrip().partition("(")
    operands, _, rest = rest.partition(")")
    return opcode, operands, rest


_NOT_SCOPES = {"checkpoint", "rematted_computation", "while", "body", "cond", "closed_call"}


def _network_part(op_name: str, depth: int) -> str:
    """The network part of an operation's op_name, `depth` scopes below the model: "jit(step)/
    transpose(jvp(VoxelKP))/conv2/jvp(VoxelKP)/conv2/checkpoint/rematted_computation/down/conv/
    dot_general" -> "conv2/down" at depth 2 (a rematerialised part's path repeats inside its
    backward). Operations outside the network count under their first scope below the step."""
    # the first scope is the jitted function, the last the operation's own primitive
    scopes = [s for s in (_scope(s) for s in op_name.split("/")[1:-1])
              if s and s not in _NOT_SCOPES]
    scopes = [s for i, s in enumerate(scopes) if i == 0 or s != scopes[i - 1]]
    if "VoxelKP" in scopes:
        below = scopes[len(scopes) - scopes[::-1].index("VoxelKP"):]
        return "/".join(below[:depth]) or "VoxelKP"
    if scopes and scopes[0] == "blocks":  # inside a stage's loop over its blocks, named from it
        return "/".join(scopes[:depth])
    return f"(outside the network: {scopes[0]})" if scopes else "(no name)"


def peak_by_component(folder: str | os.PathLike, depth: int = 2) -> dict:
    """Where the compiled train step's memory peaks, from XLA's own buffer assignment: the first
    `jit_traced_step` module dumped into `folder` (`dump_flags`). Returns {"peak_bytes": the
    bytes live at the peak instruction, "instruction": its position in the schedule of
    "instructions", "parts": {part: bytes}}, each buffer live there counted under the network
    part (`depth` scopes deep) of the operation that defines it. A buffer XLA made without a name
    (a copy, a broadcast constant, a loop's tuple) counts under the nearest named operation that
    reads it, else the one it reads; parameters under "(arguments)", what XLA copies from them
    without a name (into loops) under "(copies of the arguments)". Operations inside a stage's
    loop over its blocks are named from the loop ("blocks/block0_ssk"), not from the stage."""
    dumps = sorted(Path(folder).glob("*jit_traced_step*-live-range.txt"))
    if not dumps:
        raise FileNotFoundError(f"no train-step live ranges in {folder}: XLA_FLAGS must hold "
                                f"dump_flags({str(folder)!r}) before JAX starts")
    live_ranges = dumps[0].read_text()
    hlo = dumps[0].with_name(dumps[0].name.replace("-live-range.txt", ".txt")).read_text()
    match = _LIVE_AT_PEAK.search(live_ranges)
    instructions = {}
    for name, text in _DEFINITION.findall(hlo):
        kind, operands, rest = _instruction(text)
        instructions[name] = (kind, operands, _OP_NAME.search(rest))
    total = int(re.search(r"HloLiveRange \(max (\d+)\)", live_ranges).group(1))

    reads = {name: re.findall(r"%([\w.\-]+)", operands)
             for name, (_, operands, _) in instructions.items()}
    readers: dict[str, list[str]] = {}
    for name, operands in reads.items():
        for operand in operands:
            readers.setdefault(operand, []).append(name)

    def nearest(name: str, neighbours: dict[str, list[str]], found, through=lambda n: True):
        """The nearest instruction (breadth first along `neighbours`, stepping only onto those
        `through` accepts) for which `found` holds, or None."""
        frontier, seen = [name], {name}
        while frontier:
            frontier = [n for f in frontier for n in neighbours.get(f, ())
                        if n not in seen and through(n)]
            seen.update(frontier)
            hit = next((n for n in frontier if found(n)), None)
            if hit is not None:
                return hit
        return None

    def has_name(n: str) -> bool:
        return n in instructions and instructions[n][2] is not None

    def is_parameter(n: str) -> bool:
        return instructions.get(n, ("",))[0] == "parameter"

    def part(name: str) -> str:
        kind, _, op_name = instructions.get(name, ("?", "", None))
        if kind == "parameter":
            return "(arguments)"
        if op_name:
            return _network_part(op_name.group(1), depth)
        # a copy of a parameter through unnamed instructions only (into a loop, say)
        if nearest(name, reads, is_parameter, lambda n: is_parameter(n) or not has_name(n)):
            return "(copies of the arguments)"
        op = nearest(name, readers, has_name) or nearest(name, reads, has_name)
        return (_network_part(instructions[op][2].group(1), depth) if op
                else f"(unnamed {kind})")

    parts: dict[str, int] = {}
    for name, size in _LIVE_BUFFER.findall(match.group(2)):
        where = part(name.lstrip("%"))
        parts[where] = parts.get(where, 0) + int(size)
    return dict(peak_bytes=sum(parts.values()), instruction=int(match.group(1)),
                instructions=total, parts=dict(sorted(parts.items(), key=lambda kv: -kv[1])))
