"""The range images of a Waymo v2 `lidar` or `lidar_pose` file, read frame by frame.

These files hold one row per (timestamp, laser) and are large (hundreds of MB per segment), so
only their key columns are read up front; range images are then read one Parquet row group at a
time, each group once, and freed after the last frame that needs it.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from voxelkp_jax.data.waymo import files
from voxelkp_jax.data.waymo.files import WaymoFileError


class RangeImageRows:
    """Range images of `lasers` and `returns` in one `lidar` or `lidar_pose` file.

    Attributes:
      timestamps: [F] int64 sorted timestamps in the file; each has one row for every laser.
    """

    def __init__(self, path: Path, component: str, segment: str, lasers: Sequence[int],
                 returns: Sequence[int]):
        self.path, self.lasers, self.returns = path, tuple(lasers), tuple(returns)
        self._columns = {r: files.range_image_columns(component, r) for r in self.returns}
        key_columns = list(files.COMPONENT_COLUMNS[component])
        value_columns = [c for pair in self._columns.values() for c in pair]
        self._parquet = files.open_parquet(path, component, key_columns + value_columns)
        keys = files.read_columns(self._parquet, path, key_columns)
        files.check_segment_column(keys, path, segment)
        timestamps = files.numbers(keys, files.KEY_TIMESTAMP, np.int64, path)
        laser_names = files.numbers(keys, files.KEY_LASER, np.int64, path)
        metadata = self._parquet.metadata
        self._group_starts = np.cumsum(
            [0] + [metadata.row_group(i).num_rows for i in range(metadata.num_row_groups)])
        self.timestamps = np.unique(timestamps)

        rows_of_key = {}
        for row, key in enumerate(zip(timestamps.tolist(), laser_names.tolist(), strict=True)):
            rows_of_key.setdefault(key, []).append(row)
        for frame_ts in self.timestamps.tolist():
            for laser in self.lasers:
                found = rows_of_key.get((frame_ts, laser), [])
                if len(found) != 1:
                    raise WaymoFileError(f"{path}: {len(found)} rows for laser {laser} at "
                                         f"timestamp {frame_ts}, expected 1; choose other lasers "
                                         "or download the file again")
        self._row = {key: rows[0] for key, rows in rows_of_key.items()}

    def images(self, timestamps: Sequence[int]) -> Iterator[dict[tuple[int, int], np.ndarray]]:
        """For each timestamp in turn, {(laser, return): [H, W, C] float32 range image}."""
        absent = sorted(set(timestamps) - set(self.timestamps.tolist()))
        if absent:
            raise WaymoFileError(f"{self.path}: no rows at {len(absent)} timestamps of the segment "
                                 f"(first {absent[0]}); the files come from different versions of "
                                 "the segment, download them again")
        groups_of_frame = [{self._group(self._row[ts, laser]) for laser in self.lasers}
                           for ts in timestamps]
        frames_left = {}
        for groups in groups_of_frame:
            for group in groups:
                frames_left[group] = frames_left.get(group, 0) + 1
        value_columns = [c for pair in self._columns.values() for c in pair]
        cache = {}
        for frame_ts, groups in zip(timestamps, groups_of_frame, strict=True):
            for group in groups - cache.keys():
                cache[group] = files.read_columns(self._parquet, self.path, value_columns, group)
            yield {(laser, r): self._image(cache, frame_ts, laser, r)
                   for laser in self.lasers for r in self.returns}
            for group in groups:
                frames_left[group] -= 1
                if not frames_left[group]:
                    del cache[group]

    def close(self) -> None:
        """Closes the Parquet file (a split has hundreds of segments; do not keep them all open)."""
        self._parquet.close()

    def _group(self, row: int) -> int:
        return int(np.searchsorted(self._group_starts, row, side="right") - 1)

    def _image(self, cache, frame_ts: int, laser: int, return_index: int) -> np.ndarray:
        row = self._row[frame_ts, laser]
        group = self._group(row)
        local = row - int(self._group_starts[group])
        values_column, shape_column = self._columns[return_index]
        values = cache[group].column(values_column)[local].values
        shape = cache[group].column(shape_column)[local].as_py()
        where = f"{self.path}: laser {laser} at timestamp {frame_ts}"
        if values is None or shape is None:
            raise WaymoFileError(f"{where}: {values_column!r} or {shape_column!r} is null; decode "
                                 "return 1 only, or download the file again")
        if len(shape) != 3 or int(np.prod(shape)) != len(values):
            raise WaymoFileError(f"{where}: {len(values)} range image values do not fit the shape "
                                 f"{shape} (expected [H, W, C])")
        return np.asarray(values.to_numpy(zero_copy_only=False), np.float32).reshape(shape)
