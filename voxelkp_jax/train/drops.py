"""Capacity overflow during training, never silent (docs/design.md, Training).

The input side drops points over `input.point_capacity`, voxels over `data.max_voxels` and boxes
over `input.max_objects`; the network drops rows over each `model.capacities` entry. The train
step counts all of them per batch ("dropped/..." and "overflow/..." metrics); `DropWatch`
remembers how often each overflowed and, once most batches have overflowed something, says so
once with the numbers.
"""

from __future__ import annotations

from collections.abc import Mapping

MIN_BATCHES = 10  # batches seen before judging whether overflow is the rule
# Step metrics that count rows lost to a capacity (other "dropped/" counts, such as points out of
# range, are not capacity problems).
CAPACITY_COUNTS = ("dropped/points_over_capacity", "dropped/voxels", "dropped/objects")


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
        """Adds one batch's step metrics ("overflow/<capacity>" and `CAPACITY_COUNTS` matter);
        returns the one-time warning when most batches so far overflowed, else None."""
        overflowed = {k: int(v) for k, v in counts.items()
                      if (k.startswith("overflow/") or k in CAPACITY_COUNTS) and int(v) > 0}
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
