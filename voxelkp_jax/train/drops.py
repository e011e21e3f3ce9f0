"""What a training batch lost to fixed capacities, counted per batch and never silent
(docs/design.md, Training).

The input side drops points over `input.point_capacity`, voxels over `data.max_voxels` and boxes
over `input.max_objects`; the network drops rows over each `model.capacities` entry. `batch_drops`
turns a host batch into counts for the metrics log; `DropWatch` remembers how often each capacity
overflowed and, once most batches have overflowed something, says so once with the numbers.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from voxelkp_jax.data.batch import Batch

MIN_BATCHES = 10  # batches seen before judging whether overflow is the rule


def batch_drops(batch: Batch) -> dict[str, int]:
    """{name: count summed over the batch's frames} of what the input pipeline dropped."""
    stats = batch.voxelize_stats
    return {"dropped_points_over_capacity": int(np.sum(batch.points_over_capacity)),
            "dropped_points_out_of_range": int(np.sum(stats.points_out_of_range)),
            "dropped_points_nonfinite": int(np.sum(stats.points_nonfinite)),
            "dropped_points_in_dropped_voxels": int(np.sum(stats.points_in_dropped_voxels)),
            "dropped_voxels": int(np.sum(stats.voxels_dropped)),
            "dropped_objects": int(np.sum(batch.objects_over_capacity))}


OVERFLOWING = ("dropped_points_over_capacity", "dropped_voxels", "dropped_objects")


class DropWatch:
    """Counts, per capacity, the batches that overflowed it and the rows lost.

    Args:
      capacities: {name: capacity per frame} for the message (e.g. "overflow/conv2": 90_000).
    """

    def __init__(self, capacities: Mapping[str, int] | None = None):
        self.capacities = dict(capacities or {})
        self.batches = 0
        self.batches_overflowing = 0
        self.overflowing = {}   # name -> batches that overflowed it
        self.lost = {}          # name -> rows lost in total
        self.warned = False

    def update(self, counts: Mapping[str, int]) -> str | None:
        """Adds one batch's counts ("overflow/<capacity>" and the `OVERFLOWING` input counts
        matter); returns the one-time warning when most batches so far overflowed, else None."""
        overflowed = {k: int(v) for k, v in counts.items()
                      if (k.startswith("overflow/") or k in OVERFLOWING) and int(v) > 0}
        self.batches += 1
        self.batches_overflowing += bool(overflowed)
        for name, count in overflowed.items():
            self.overflowing[name] = self.overflowing.get(name, 0) + 1
            self.lost[name] = self.lost.get(name, 0) + count
        mostly = 2 * self.batches_overflowing > self.batches
        if self.warned or self.batches < MIN_BATCHES or not mostly:
            return None
        self.warned = True
        return self.message()

    def message(self) -> str:
        parts = []
        for name in sorted(self.overflowing, key=lambda n: -self.lost[n]):
            capacity = self.capacities.get(name)
            per_batch = self.lost[name] / self.overflowing[name]
            parts.append(f"{name} on {self.overflowing[name]} ({per_batch:,.0f} rows per "
                         "overflowing batch" + (f", capacity {capacity:,} per frame" if capacity
                                                else "") + ")")
        return (f"capacities overflow on {self.batches_overflowing} of {self.batches} batches: "
                f"{'; '.join(parts)}. Raise the named capacities (model.capacities, "
                "data.max_voxels, input.point_capacity, input.max_objects) in the config")
