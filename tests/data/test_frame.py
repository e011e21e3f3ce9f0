import json
from pathlib import Path

import numpy as np
import pytest

from voxelkp_jax.data.frame import (
    HUMAN,
    VEHICLE,
    Dataset,
    FrameFileError,
    FrameRecord,
    write_dataset,
)


def _frame(frame_id="f0", m=3, n=50, seed=0):
    rng = np.random.default_rng(seed)
    boxes = np.concatenate([rng.uniform(-5, 5, (m, 3)), rng.uniform(0.5, 2, (m, 3)),
                            rng.uniform(-3, 3, (m, 1))], axis=1)
    vis = rng.integers(0, 3, (m, 14))
    kps = boxes[:, None, :3] + rng.normal(0, 0.3, (m, 14, 3))
    kps[vis == 0] = np.repeat(boxes[:, None, :3], 14, axis=1)[vis == 0]
    cls = np.array([HUMAN] * (m - 1) + [VEHICLE])
    return FrameRecord.create(frame_id, rng.normal(size=(n, 5)), boxes, cls, kps, vis)


def test_roundtrip_exact(tmp_path):
    frame = _frame()
    frame.save(tmp_path / "a.npz")
    loaded = FrameRecord.load(tmp_path / "a.npz")
    assert loaded.frame_id == "f0"
    for k in FrameRecord.ARRAY_FIELDS:
        np.testing.assert_array_equal(getattr(loaded, k), getattr(frame, k))
        assert getattr(loaded, k).dtype == getattr(frame, k).dtype


def test_has_keypoints_default_and_select():
    frame = _frame(m=2)
    vis = np.zeros((2, 14))
    vis[0, 3] = 2
    frame = frame.replace(visibility=vis.astype(np.int8), has_keypoints=np.array([True, False]))
    kept = frame.select_boxes(np.array([False, True]))
    assert kept.num_boxes == 1 and not kept.has_keypoints[0]
    assert FrameRecord.create("x", np.zeros((0, 5))).num_boxes == 0


@pytest.mark.parametrize("field,value,message", [
    ("points", np.zeros((4, 3), np.float32), "points has shape"),
    ("points", np.full((4, 5), np.nan, np.float32), "NaN"),
    ("visibility", np.full((3, 14), 5, np.int8), "visibility values"),
    ("keypoints", np.zeros((3, 13, 3), np.float32), "keypoints has shape"),
])
def test_validation_names_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        _frame().replace(**{field: value})


def test_truncated_and_missing_files(tmp_path):
    _frame().save(tmp_path / "a.npz")
    data = (tmp_path / "a.npz").read_bytes()
    (tmp_path / "b.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(FrameFileError, match="b.npz"):
        FrameRecord.load(tmp_path / "b.npz")
    with pytest.raises(FrameFileError, match="no such frame file"):
        FrameRecord.load(tmp_path / "nope.npz")
    np.savez(tmp_path / "c.npz", x=np.zeros(3))
    with pytest.raises(FrameFileError, match="missing arrays"):
        FrameRecord.load(tmp_path / "c.npz")


def test_dataset_index(tmp_path):
    frames = [_frame(f"f{i}", seed=i) for i in range(3)]
    ds = write_dataset(tmp_path / "ds", frames, info={"source": "test"})
    assert len(ds) == 3 and ds.frame_ids == ["f0", "f1", "f2"] and ds.info["source"] == "test"
    np.testing.assert_array_equal(ds[2].points, frames[2].points)
    assert [f.frame_id for f in Dataset(tmp_path / "ds")] == ["f0", "f1", "f2"]
    assert not list((tmp_path / "ds").rglob("*.tmp"))
    (tmp_path / "ds" / "index.json").write_text("{not json")
    with pytest.raises(FrameFileError, match="corrupt dataset index"):
        Dataset(tmp_path / "ds")
    with pytest.raises(FrameFileError, match="no dataset index"):
        Dataset(tmp_path / "elsewhere")
    with pytest.raises(ValueError, match="duplicate frame id"):
        write_dataset(tmp_path / "dup", [frames[0], frames[0]])


def test_atomic_write_leaves_nothing_on_crash(tmp_path):
    from voxelkp_jax.atomic import atomic_path
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "r.json") as tmp:
            open(tmp, "w").write("half")
            raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []


def _npz_files(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*.npz"))


def test_shorter_rewrite_leaves_no_stale_frames(tmp_path):
    write_dataset(tmp_path / "ds", [_frame(f"old{i}", seed=i) for i in range(3)])
    ds = write_dataset(tmp_path / "ds", [_frame("new0", seed=5)], overwrite=True)
    assert ds.frame_ids == ["new0"] and _npz_files(tmp_path / "ds") == ds.files
    assert ds[0].frame_id == "new0"


def test_interrupted_rewrite_keeps_the_old_dataset_whole(tmp_path):
    old = write_dataset(tmp_path / "ds", [_frame(f"old{i}", seed=i) for i in range(3)])
    seen_mid_write = []

    def frames():
        for i in range(3):
            if i == 2:  # two new frames are on disk: a reader must still see only the old ones
                ds = Dataset(tmp_path / "ds")
                seen_mid_write.extend(frame.frame_id for frame in ds)
                raise RuntimeError("killed mid-way")
            yield _frame(f"new{i}", seed=10 + i)

    with pytest.raises(RuntimeError, match="killed mid-way"):
        write_dataset(tmp_path / "ds", frames(), overwrite=True)
    assert seen_mid_write == ["old0", "old1", "old2"]
    after = Dataset(tmp_path / "ds")
    assert [frame.frame_id for frame in after] == old.frame_ids
    assert _npz_files(tmp_path / "ds") == old.files


def test_rewrite_removes_leftovers_and_the_old_frames_folder(tmp_path):
    root = tmp_path / "ds"
    write_dataset(root, [_frame("a")])
    index = json.loads((root / "index.json").read_text())
    (root / Path(index["files"][0]).parent).rename(root / "frames")  # an older dataset's layout
    index["files"] = ["frames/000000.npz"]
    (root / "index.json").write_text(json.dumps(index))
    assert Dataset(root)[0].frame_id == "a"
    (root / ".frames-0123456789ab.tmp").mkdir()  # what a killed write leaves
    _frame("x").save(root / ".frames-0123456789ab.tmp" / "000000.npz")
    (root / "frames-ba9876543210").mkdir()  # not listed, so not known to be a write's: kept
    (root / "notes.txt").write_text("kept")
    ds = write_dataset(root, [_frame("b")], overwrite=True)
    assert sorted(p.name for p in root.iterdir()) == sorted(
        ["index.json", "notes.txt", "frames-ba9876543210", Path(ds.files[0]).parent.name])


def test_frame_file_must_hold_the_frame_its_index_lists(tmp_path):
    ds = write_dataset(tmp_path / "ds", [_frame("f0", seed=0), _frame("f1", seed=1)])
    a, b = (tmp_path / "ds" / f for f in ds.files)
    a.rename(tmp_path / "swap")
    b.rename(a)
    (tmp_path / "swap").rename(b)
    with pytest.raises(FrameFileError, match=r"holds frame 'f1', but .*index.json lists 'f0' at "
                                              r"position 0"):
        Dataset(tmp_path / "ds")[0]
