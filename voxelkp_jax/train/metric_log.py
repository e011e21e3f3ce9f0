"""Where a run's numbers go: WORKDIR/metrics.jsonl (one JSON object per line) and TensorBoard event
files in WORKDIR/tensorboard, written without TensorFlow (tensorboardX), so `tensorboard --logdir
WORKDIR` shows them.

A resumed run continues both from its checkpoint: records of later steps, written before the
kill, are dropped from metrics.jsonl and purged from TensorBoard (the resumed run writes them
again).
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path

from tensorboardX import SummaryWriter

from voxelkp_jax.atomic import write_text_atomic

METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"


def tensorboard_tag(split: str, name: str) -> str:
    """TensorBoard's tag for a metric: characters it rejects (spaces, @) become "_"."""
    return re.sub(r"[^-/\w.]", "_", f"{split}/{name}")


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


class MetricLog:
    """Appends `{"step": s, "split": "train" | "val", name: value, ...}` records.

    Args:
      workdir: the run's folder.
      resume_step: the step the run continues from (0 for a new run); records after it are dropped.
    """

    def __init__(self, workdir: str | os.PathLike, resume_step: int = 0):
        self.path = Path(workdir) / METRICS_FILE
        if self.path.exists():
            kept = [line for line in self.path.read_text().splitlines()
                    if _complete_record_before(line, resume_step)]
            write_text_atomic(self.path, "".join(f"{line}\n" for line in kept))
        self._file = self.path.open("a")
        self._board = SummaryWriter(str(Path(workdir) / TENSORBOARD_DIR),
                                    purge_step=resume_step + 1 if resume_step else None)

    def write(self, step: int, split: str, values: Mapping[str, float]) -> dict:
        """Logs `values` (scalars) of `split` at `step`; non-finite values are logged as null in
        JSON and skipped in TensorBoard. Returns the record."""
        record = {"step": int(step), "split": split}
        record.update({name: _finite_or_none(float(v)) for name, v in values.items()})
        self._file.write(json.dumps(record, allow_nan=False) + "\n")
        self._file.flush()
        for name, value in record.items():
            if name not in ("step", "split") and value is not None:
                self._board.add_scalar(tensorboard_tag(split, name), value, int(step))
        return record

    def close(self) -> None:
        self._file.close()
        self._board.close()

    def __enter__(self) -> MetricLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _complete_record_before(line: str, resume_step: int) -> bool:
    """Whether `line` is a whole record of a step the resumed run will not write again (a kill can
    leave the last line cut)."""
    try:
        return json.loads(line)["step"] <= resume_step
    except (json.JSONDecodeError, KeyError, TypeError):
        return False


def read_metrics(workdir: str | os.PathLike) -> list[dict]:
    """The records of a run's metrics.jsonl, in order."""
    path = Path(workdir) / METRICS_FILE
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
