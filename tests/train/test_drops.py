"""Counting what fixed capacities drop (voxelkp_jax.train.drops)."""

from voxelkp_jax.train.drops import MIN_BATCHES, DropWatch


def test_watch_warns_once_when_most_batches_overflow():
    watch = DropWatch({"overflow/conv2": 1000})
    # Points out of range are not a capacity problem: they never count as overflow.
    messages = [watch.update({"overflow/conv2": 50 if i % 3 else 0, "dropped/voxels": 0,
                              "dropped/points_out_of_range": 7, "loss": 3.0})
                for i in range(3 * MIN_BATCHES)]
    warned = [m for m in messages if m]
    assert len(warned) == 1
    assert messages.index(warned[0]) == MIN_BATCHES - 1
    assert "overflow on 6 of 10 batches" in warned[0]
    assert "overflow/conv2 on 6 (50 rows per overflowing batch, capacity 1,000 per frame)" in \
        warned[0]


def test_watch_stays_quiet_when_overflow_is_rare():
    watch = DropWatch()
    assert not any(watch.update({"dropped/objects": int(i % 4 == 0)}) for i in range(40))
    assert watch.overflowing == {"dropped/objects": 10} and watch.lost == {"dropped/objects": 10}
