"""The training input iterator: seeded per-epoch shuffling, process sharding, background prefetch,
and a position that can be saved and restored.

Everything random is a pure function of the position, never of timing: epoch e's order is a
permutation drawn from `(seed, e)`, frame i's augmentation from `(seed, e, i)`, and batch k's point
sampling from `(seed, e, process, k)`. So a restored iterator yields exactly the batches the
uninterrupted one would have, whatever the prefetch thread had already computed.

An epoch is `batches_per_epoch` full batches on each process; process p of P takes the p-th of P
equal slices of the epoch's order, so every process runs the same number of steps and batch shapes
never change. The few frames that do not fill a process's last batch are left over that epoch: with
shuffling, different ones each epoch; without, each epoch starts where the previous one stopped
(the order rotates through the source), so the leftovers lead the next epoch and no frame is
left out for good.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Protocol

import numpy as np

from voxelkp_jax.data.frame import FrameRecord
from voxelkp_jax.data.transforms.augment import Transform

_FRAME_STREAM, _BATCH_STREAM = 0, 1
_POLL_SECONDS = 0.05


class FrameSource(Protocol):
    """Anything indexable by position with a length: a `Dataset`, a list, `OnTheFlyFrames`."""

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> FrameRecord: ...


Collate = Callable[[Sequence[FrameRecord], np.random.Generator, np.ndarray], Any]


class OnTheFlyFrames:
    """A source whose frame i is `make_frame(first_seed + i)`, made when read.

    For example `OnTheFlyFrames(synthetic.generate_frame, 100_000)` trains on generated frames
    without writing them; give validation a disjoint `first_seed`. Whatever reads every frame
    generates every frame (100k procedural frames take about 9 hours on 2 cores): build the
    ground-truth database from a slice, `build_gt_database(itertools.islice(source, 2000))`, and
    train on all positions (`indices=None`) instead of `filters.frames_with_keypoints(source)`.
    """

    def __init__(self, make_frame: Callable[[int], FrameRecord], length: int, first_seed: int = 0):
        if length < 1:
            raise ValueError(f"an on-the-fly source needs at least one frame, got length {length}")
        self.make_frame, self.length, self.first_seed = make_frame, length, first_seed

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> FrameRecord:
        if not 0 <= i < self.length:
            raise IndexError(f"frame {i} of an on-the-fly source of {self.length}")
        return self.make_frame(self.first_seed + i)


class _End:
    """Put by the worker after the last epoch."""


class _Failure:
    def __init__(self, error: BaseException):
        self.error = error


class InputIterator:
    """Yields batches built from `source` by `transform` (per frame) and `collate` (per batch).

    Args:
      source: the frames.
      collate: `(frames, rng, frame_index [B]) -> batch`, e.g. a `batch.Batcher`.
      batch_size: frames per batch on this process.
      seed: fixes the order and all augmentation.
      transform: `(frame, rng) -> frame`, e.g. `training_transform(...)`; None for none.
      indices: source positions to use (e.g. `filters.frames_with_keypoints(source)`); default all.
      shuffle: shuffle each epoch (False: source order, each epoch going on where the last
        stopped).
      process_index, process_count: this process's slice (for multi-host, `jax.process_index()` and
        `jax.process_count()`).
      num_epochs: stop after this many epochs; None runs forever.
      prefetch: batches computed ahead by the background thread (at least 1).
      frame_workers: threads that read and transform a batch's frames in parallel (NumPy releases
        the interpreter lock in its large operations); 1 reads them one after another.
    Use as a context manager, or call `close()`, to stop the thread.
    """

    def __init__(self, source: FrameSource, collate: Collate, *, batch_size: int, seed: int,
                 transform: Transform | None = None, indices: Sequence[int] | None = None,
                 shuffle: bool = True, process_index: int = 0, process_count: int = 1,
                 num_epochs: int | None = None, prefetch: int = 2, frame_workers: int = 1):
        if not 0 <= process_index < process_count:
            raise ValueError(f"process_index {process_index} must lie in [0, process_count "
                             f"{process_count})")
        if min(batch_size, prefetch, frame_workers) < 1:
            raise ValueError(f"batch_size ({batch_size}), prefetch ({prefetch}) and frame_workers "
                             f"({frame_workers}) must be at least 1")
        self.source, self.collate, self.transform = source, collate, transform
        self.batch_size, self.seed, self.shuffle = batch_size, seed, shuffle
        self.process_index, self.process_count = process_index, process_count
        self.num_epochs, self.prefetch, self.frame_workers = num_epochs, prefetch, frame_workers
        self.indices = np.arange(len(source)) if indices is None else np.asarray(indices, np.int64)
        self.batches_per_epoch = len(self.indices) // process_count // batch_size
        self.frames_per_process = self.batches_per_epoch * batch_size  # read per epoch
        if self.batches_per_epoch == 0:
            raise ValueError(f"{len(self.indices)} frames over {process_count} processes do not "
                             f"fill one batch of {batch_size}; use more frames or a smaller batch")
        self._epoch, self._index = 0, 0
        self._queue: queue.Queue | None = None
        self._stop: threading.Event | None = None
        self._thread: threading.Thread | None = None
        self._finished = False

    def state(self) -> dict[str, int]:
        """The position of the next batch `next()` returns: {"epoch": e, "index": k}."""
        return {"epoch": self._epoch, "index": self._index}

    def restore(self, state: dict[str, int]) -> None:
        """Moves to a position saved by `state()`: `next()` then returns the batch that was next
        when it was saved. Prefetched batches are dropped."""
        try:
            epoch, index = int(state["epoch"]), int(state["index"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"input iterator state must be {{'epoch': int, 'index': int}}, got "
                             f"{state!r}") from e
        if epoch < 0 or not 0 <= index < self.batches_per_epoch:
            raise ValueError(f"input iterator state {state!r} is out of range: this iterator has "
                             f"{self.batches_per_epoch} batches per epoch")
        self._stop_worker()
        self._epoch, self._index, self._finished = epoch, index, False

    def epoch_order(self, epoch: int) -> np.ndarray:
        """[frames_per_process] source positions this process reads in `epoch`, in order."""
        if self.shuffle:
            order = np.random.default_rng([self.seed, epoch]).permutation(self.indices)
        else:
            frames_per_epoch = self.frames_per_process * self.process_count
            order = np.roll(self.indices, -(epoch * frames_per_epoch % len(self.indices)))
        start = self.process_index * self.frames_per_process
        return order[start:start + self.frames_per_process]

    def make_batch(self, epoch: int, index: int):
        """Builds batch `index` of `epoch` (what the worker thread runs)."""
        positions = self.epoch_order(epoch)[index * self.batch_size:(index + 1) * self.batch_size]

        def read(i: int) -> FrameRecord:
            frame = self.source[int(i)]
            if self.transform is not None:
                rng = np.random.default_rng([self.seed, epoch, _FRAME_STREAM, i])
                frame = self.transform(frame, rng)
            return frame

        if self.frame_workers == 1:
            frames = [read(i) for i in positions]
        else:
            with ThreadPoolExecutor(self.frame_workers, thread_name_prefix="voxelkp-frames") as p:
                frames = list(p.map(read, positions))
        rng = np.random.default_rng([self.seed, epoch, _BATCH_STREAM, self.process_index, index])
        return self.collate(frames, rng, positions)

    def _following(self, epoch: int, index: int) -> tuple[int, int]:
        return (epoch, index + 1) if index + 1 < self.batches_per_epoch else (epoch + 1, 0)

    def __iter__(self) -> InputIterator:
        return self

    def __next__(self):
        if self._finished or (self.num_epochs is not None and self._epoch >= self.num_epochs):
            raise StopIteration
        if self._thread is None:
            self._start_worker()
        item = self._queue.get()
        if isinstance(item, _End):
            self._finished = True
            raise StopIteration
        if isinstance(item, _Failure):
            self._stop_worker()  # the position stays at the failed batch: a retry rebuilds it
            raise item.error
        batch, (self._epoch, self._index) = item
        return batch

    def close(self) -> None:
        """Stops the background thread and drops prefetched batches; the position stays."""
        self._stop_worker()

    def __enter__(self) -> InputIterator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _start_worker(self) -> None:
        self._queue = queue.Queue(maxsize=self.prefetch)
        self._stop = threading.Event()
        args = (self._epoch, self._index, self._queue, self._stop)
        self._thread = threading.Thread(target=self._work, args=args, name="voxelkp-input",
                                        daemon=True)
        self._thread.start()

    def _stop_worker(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        while self._thread.is_alive():
            try:  # unblock a worker waiting for room in the queue
                self._queue.get(timeout=_POLL_SECONDS)
            except queue.Empty:
                pass
        self._thread.join()
        self._thread = self._queue = self._stop = None

    def _work(self, epoch: int, index: int, out: queue.Queue, stop: threading.Event) -> None:
        while not stop.is_set():
            if self.num_epochs is not None and epoch >= self.num_epochs:
                item = _End()
            else:
                try:
                    item = (self.make_batch(epoch, index), self._following(epoch, index))
                except BaseException as e:  # noqa: BLE001 - the consumer re-raises it
                    item = _Failure(e)
            while not stop.is_set():
                try:
                    out.put(item, timeout=_POLL_SECONDS)
                    break
                except queue.Full:
                    continue
            if not isinstance(item, tuple):
                return
            epoch, index = item[1]
