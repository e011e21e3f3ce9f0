import itertools
import threading
import time

import jax
import numpy as np
import pytest

from support.tiny_scenes import make_scene
from voxelkp_jax.boxes import points_in_boxes
from voxelkp_jax.data.batch import BatchConfig, Batcher
from voxelkp_jax.data.frame import HUMAN, write_dataset
from voxelkp_jax.data.pipeline import InputIterator, OnTheFlyFrames
from voxelkp_jax.data.transforms.gt_database import build_gt_database
from voxelkp_jax.data.transforms.training_transform import training_transform

POINT_RANGE = (-10.0, -10.0, -1.0, 10.0, 10.0, 3.0)
FRAMES = [make_scene(seed, num_humans=1 + seed % 3) for seed in range(10)]


def _positions(frames, rng, positions):
    """A collate that keeps what identifies a batch: the positions, a draw, the augmented points."""
    return positions.copy(), int(rng.integers(1 << 30)), [f.points.copy() for f in frames]


def _take(iterator, n):
    return [next(iterator) for _ in range(n)]


def test_epochs_are_seeded_permutations():
    it = InputIterator(FRAMES, _positions, batch_size=2, seed=3, num_epochs=3)
    epochs = [np.concatenate([b[0] for b in _take(it, 5)]) for _ in range(3)]
    assert list(it) == []
    for order in epochs:
        assert sorted(order) == list(range(10))
    assert not np.array_equal(epochs[0], epochs[1])
    np.testing.assert_array_equal(epochs[1], InputIterator(FRAMES, _positions, batch_size=2, seed=3)
                                  .epoch_order(1))
    other_seed = InputIterator(FRAMES, _positions, batch_size=2, seed=4)
    assert not np.array_equal(other_seed.epoch_order(0), epochs[0])
    in_order = InputIterator(FRAMES, _positions, batch_size=2, seed=3, shuffle=False)
    np.testing.assert_array_equal(in_order.epoch_order(5), np.arange(10))


def test_processes_get_disjoint_equal_slices():
    iterators = [InputIterator(FRAMES, _positions, batch_size=1, seed=0, process_index=p,
                               process_count=3, indices=np.arange(1, 10)) for p in range(3)]
    for epoch in range(2):
        orders = [it.epoch_order(epoch) for it in iterators]
        assert all(len(o) == 3 for o in orders)
        assert sorted(np.concatenate(orders)) == list(range(1, 10))
    assert {it.batches_per_epoch for it in iterators} == {3}
    with pytest.raises(ValueError, match="process_index"):
        InputIterator(FRAMES, _positions, batch_size=1, seed=0, process_index=3, process_count=3)
    with pytest.raises(ValueError, match="do not fill one batch"):
        InputIterator(FRAMES, _positions, batch_size=4, seed=0, process_count=3)


def _epochs_of_batches(iterator, num_epochs):
    """[epoch][batch] source positions of the batches `iterator` yields, checking that each batch
    holds the frames at its positions."""
    epochs = []
    for _ in range(num_epochs):
        batches = _take(iterator, iterator.batches_per_epoch)
        for positions, _, points in batches:
            for position, frame_points in zip(positions, points, strict=True):
                np.testing.assert_array_equal(frame_points, FRAMES[position].points)
        epochs.append([list(positions) for positions, _, _ in batches])
    return epochs


@pytest.mark.parametrize("shuffle", [True, False])
@pytest.mark.parametrize("process_count, batch_size, indices", [(3, 1, range(1, 10)),
                                                                (2, 2, range(10))])
def test_process_shards_of_the_yielded_batches(shuffle, process_count, batch_size, indices):
    shards = []
    for p in range(process_count):
        with InputIterator(FRAMES, _positions, batch_size=batch_size, seed=5, shuffle=shuffle,
                           indices=list(indices), process_index=p, process_count=process_count,
                           num_epochs=3) as it:
            shards.append(_epochs_of_batches(it, 3))
            assert list(it) == []
    used = len(indices) // process_count // batch_size * batch_size * process_count
    seen = set()
    for epoch in range(3):
        frames = [f for shard in shards for batch in shard[epoch] for f in batch]
        assert len(set(frames)) == len(frames) == used  # disjoint shards, equal and full
        assert set(frames) <= set(indices)
        seen |= set(frames)
        if used == len(indices):
            assert set(frames) == set(indices)  # together they cover the epoch
    assert seen == set(indices)  # leftovers are not the same frames every epoch


def test_without_shuffling_each_epoch_goes_on_where_the_last_stopped():
    with InputIterator(FRAMES, _positions, batch_size=3, seed=0, shuffle=False) as it:
        epochs = [sum(epoch, []) for epoch in _epochs_of_batches(it, 3)]
    assert epochs == [list(range(9)), [9, *range(8)], [8, 9, *range(7)]]


def _same(a, b):
    leaves = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    return all(np.array_equal(x, y) for x, y in leaves)


def test_restore_resumes_on_the_exact_next_batch():
    database = build_gt_database(make_scene(100 + s, num_humans=4) for s in range(3))
    transform = training_transform(POINT_RANGE, database=database)
    batcher = Batcher(BatchConfig(point_range=POINT_RANGE, voxel_size=(0.5, 0.5, 0.5),
                                  max_voxels=256, point_capacity=2000, max_objects=16))

    def make():
        return InputIterator(FRAMES, batcher, batch_size=3, seed=7, transform=transform, prefetch=2)

    with make() as it:
        uninterrupted = _take(it, 7)  # 3 batches per epoch: crosses two epoch boundaries
    with make() as it:
        _take(it, 4)
        state = it.state()
    assert state == {"epoch": 1, "index": 1}
    with make() as it:
        it.restore(state)
        resumed = _take(it, 3)
    for a, b in zip(uninterrupted[4:], resumed, strict=True):
        assert _same(a, b)
    assert not _same(uninterrupted[0], uninterrupted[3])
    assert uninterrupted[0].box_mask.any()


def test_restore_rejects_bad_state_and_drops_prefetched_batches():
    with InputIterator(FRAMES, _positions, batch_size=2, seed=0) as it:
        first = _take(it, 3)
        it.restore({"epoch": 0, "index": 1})
        np.testing.assert_array_equal(next(it)[0], first[1][0])
        with pytest.raises(ValueError, match="out of range"):
            it.restore({"epoch": 0, "index": 5})
        with pytest.raises(ValueError, match="'epoch': int"):
            it.restore({"step": 3})


class _BrokenSource:
    def __len__(self):
        return 6

    def __getitem__(self, i):
        if i == 4:
            raise OSError(f"frame {i} is unreadable")
        return FRAMES[i]


def test_worker_errors_reach_the_consumer():
    with InputIterator(_BrokenSource(), _positions, batch_size=1, seed=0, shuffle=False) as it:
        _take(it, 4)
        with pytest.raises(OSError, match="frame 4 is unreadable"):
            next(it)
        assert it.state() == {"epoch": 0, "index": 4}
        with pytest.raises(OSError, match="frame 4"):
            next(it)


class _CountingSource:
    def __init__(self):
        self.reads = 0

    def __len__(self):
        return len(FRAMES)

    def __getitem__(self, i):
        self.reads += 1
        return FRAMES[i]


def test_prefetch_runs_ahead_and_close_stops_the_thread():
    source = _CountingSource()
    it = InputIterator(source, _positions, batch_size=1, seed=0, prefetch=3)
    next(it)
    deadline = time.monotonic() + 10
    # One consumed, three waiting in the queue.
    while source.reads < 4 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert source.reads >= 4
    assert "voxelkp-input" in [t.name for t in threading.enumerate()]
    it.close()
    assert "voxelkp-input" not in [t.name for t in threading.enumerate()]
    assert it.state() == {"epoch": 0, "index": 1}
    it.close()


def test_training_transform_keeps_labelled_humans_and_is_seeded():
    frame = make_scene(3, num_humans=3)
    vehicle = frame.boxes[~frame.has_keypoints]
    database = build_gt_database(make_scene(200 + s, num_humans=4) for s in range(4))
    paste_only = training_transform(POINT_RANGE, augment=None, database=database)
    pasted = paste_only(frame, np.random.default_rng(5))
    assert pasted.num_boxes > 3  # pasted humans joined the three
    assert not points_in_boxes(pasted.points[:, :3], vehicle).any()
    bare = training_transform(POINT_RANGE, augment=None)(frame, np.random.default_rng(5))
    # The vehicle's points went with it.
    assert bare.num_boxes == 3 and bare.num_points == frame.num_points - 40
    transform = training_transform(POINT_RANGE, database=database)
    for out in (pasted, transform(frame, np.random.default_rng(5))):
        assert np.all(out.box_class == HUMAN) and out.has_keypoints.all()
        assert points_in_boxes(out.points[:, :3], out.boxes).any(axis=0).all()
    np.testing.assert_array_equal(transform(frame, np.random.default_rng(6)).points,
                                  transform(frame, np.random.default_rng(6)).points)


def test_dataset_and_on_the_fly_sources_with_parallel_frame_workers(tmp_path):
    dataset = write_dataset(tmp_path / "ds", FRAMES[:6])
    transform = training_transform(POINT_RANGE)
    runs = []
    for workers in (1, 3):
        with InputIterator(dataset, _positions, batch_size=3, seed=1, transform=transform,
                           frame_workers=workers, num_epochs=1) as it:
            runs.append(list(it))
    assert len(runs[0]) == 2
    for a, b in zip(*runs, strict=True):
        assert _same(a, b)
    generated = OnTheFlyFrames(lambda seed: make_scene(seed), 4, first_seed=20)
    assert generated[1].frame_id == "scene21"
    with pytest.raises(IndexError):
        generated[4]
    with InputIterator(generated, _positions, batch_size=2, seed=0, shuffle=False) as it:
        np.testing.assert_array_equal(next(it)[2][0], make_scene(20).points)


def test_the_documented_gt_database_slice_of_an_on_the_fly_source_generates_only_the_slice():
    made = []
    generated = OnTheFlyFrames(lambda seed: made.append(seed) or make_scene(seed), 100_000)
    database = build_gt_database(itertools.islice(generated, 3))
    assert made == [0, 1, 2]
    assert set(database.frame_ids) == {"scene0", "scene1", "scene2"}


def test_training_transform_of_frames_without_boxes_or_points():
    scene = make_scene(4)
    empty = scene.replace(points=np.zeros((0, 5), np.float32))
    database = build_gt_database([make_scene(300)])
    for frame in (empty, scene.select_boxes(np.zeros(scene.num_boxes, bool))):
        out = training_transform(POINT_RANGE, database=database)(frame, np.random.default_rng(0))
        assert np.all(points_in_boxes(out.points[:, :3], out.boxes).sum(axis=0) > 0)
