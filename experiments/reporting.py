"""What the experiments commands report: timings of jitted functions, and tables."""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable, Iterable, Sequence

import jax


@dataclasses.dataclass(frozen=True)
class Timing:
    """compile_s: wall seconds to lower and compile; compile_cpu_s: process CPU seconds of the same
    (the steadier figure on a machine shared with other jobs); run_s: median wall seconds of one
    run; result: the last run's output; run_cpu_s: median process CPU seconds of one run."""

    compile_s: float
    compile_cpu_s: float
    run_s: float
    result: object
    run_cpu_s: float


def timed(fn: Callable, *args, repeats: int) -> Timing:
    """Compiles `jax.jit(fn)` for `args`, runs it once untimed (first-run allocations), then
    `repeats` timed runs."""
    if repeats < 1:
        raise ValueError(f"repeats must be at least 1, got {repeats}")
    start, start_cpu = time.perf_counter(), time.process_time()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s, compile_cpu_s = time.perf_counter() - start, time.process_time() - start_cpu
    jax.block_until_ready(compiled(*args))
    runs, cpu_runs = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        result = jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - start)
        cpu_runs.append(time.process_time() - start_cpu)
    return Timing(compile_s, compile_cpu_s, statistics.median(runs), result,
                  statistics.median(cpu_runs))


def markdown_table(headings: Sequence[str], rows: Iterable[Sequence[object]],
                   align: str | None = None) -> str:
    """A Markdown table padded to column width, so it also reads well in a terminal.

    Cells are shown with `str`, None as empty. `align` has one letter per column, "l" or "r"
    (default: all left).
    """
    align = align or "l" * len(headings)
    if len(align) != len(headings) or set(align) - {"l", "r"}:
        raise ValueError(f"align {align!r} needs one 'l' or 'r' per column of {list(headings)}")
    cells = [list(headings)] + [["" if c is None else str(c) for c in row] for row in rows]
    if any(len(row) != len(headings) for row in cells):
        raise ValueError(f"every row needs {len(headings)} cells, one per column")
    widths = [max(3, *(len(row[i]) for row in cells)) for i in range(len(headings))]

    def line(row):
        padded = (c.rjust(w) if a == "r" else c.ljust(w)
                  for c, w, a in zip(row, widths, align, strict=True))
        return "| " + " | ".join(padded) + " |"

    rule = "|" + "|".join("-" * (w + 1) + ":" if a == "r" else "-" * (w + 2)
                          for w, a in zip(widths, align, strict=True)) + "|"
    return "\n".join([line(cells[0]), rule] + [line(row) for row in cells[1:]])
