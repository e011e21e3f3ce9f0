"""Dataset writers and readers never lose what a user has, and bad input gets one line.

Writers (`write_dataset`, `make_synthetic`, `convert_waymo`, `train`'s first-use splits) refuse a
folder holding anything but their own dataset unless told to `--overwrite`; a killed write never
looks like a dataset; frame counts are checked before anything is written; Waymo pages are checked
against their checksums and ranges against what a lidar can measure; readers refuse a missing split
instead of spending minutes generating it.
"""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from experiments import cli, convert_waymo, make_synthetic
from experiments.configs import default
from support import waymo_v2_segment
from support.waymo_v2_segment import SEG, write_segment
from voxelkp_jax import inputs
from voxelkp_jax.data.frame import (
    Dataset,
    DatasetExistsError,
    FrameFileError,
    FrameRecord,
    write_dataset,
)

REPO = Path(__file__).resolve().parents[2]
TINY = ["--config.input.synthetic.num_humans=(1, 1)",
        "--config.input.synthetic.lidar.num_azimuths=200"]


def _frames(n, prefix="f"):
    return [FrameRecord.create(f"{prefix}{i}", [[i, 0, 0, 0, 0]]) for i in range(n)]


def _contents(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def _one_line_error(capsys, main, argv) -> str:
    """Runs a command as its `__main__` does; returns its one error line (exit status 2), which
    may follow a progress bar's."""
    with pytest.raises(SystemExit) as exit_info:
        cli.run(main, argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("error:") == 1, err
    assert "Traceback" not in err
    return err.rstrip("\n").rsplit("\n", 1)[-1]


@pytest.fixture(scope="module")
def waymo_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("waymo")
    write_segment(root)
    return root


# Row 1: a writer refuses a folder holding anything but its own complete dataset.

def test_write_dataset_refuses_a_folder_holding_a_dataset_or_other_files(tmp_path):
    old = write_dataset(tmp_path / "ds", _frames(3, "old"), {"source": "mine"})
    before = _contents(tmp_path / "ds")
    with pytest.raises(DatasetExistsError, match=r"ds already holds a dataset of 3 frames from "
                                                 r"'mine' \(frames-[0-9a-f]{12}, index\.json\); "
                                                 r"write to a new or empty folder, or pass "
                                                 r"--overwrite"):
        write_dataset(tmp_path / "ds", _frames(1, "new"))
    assert _contents(tmp_path / "ds") == before and Dataset(tmp_path / "ds").frame_ids == \
        old.frame_ids
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetExistsError, match=r"other already holds notes\.txt; "):
        write_dataset(tmp_path / "other", _frames(1))
    assert [p.name for p in (tmp_path / "other").iterdir()] == ["notes.txt"]

    new = write_dataset(tmp_path / "ds", _frames(1, "new"), overwrite=True)
    assert new.frame_ids == ["new0"] and len(_contents(tmp_path / "ds")) == 2


def test_convert_waymo_refuses_an_out_holding_a_training_split(tmp_path, waymo_root, capsys):
    split = tmp_path / "data" / "train"
    write_dataset(split, _frames(8), {"source": "synthetic"})
    before = _contents(split)
    argv = ["--root", str(waymo_root), "--out", str(split)]
    err = _one_line_error(capsys, convert_waymo.main, argv)
    assert f"error: {split} already holds a dataset of 8 frames from 'synthetic'" in err
    assert "pass --overwrite" in err and _contents(split) == before

    convert_waymo.main([*argv, "--overwrite"])
    assert Dataset(split).frame_ids == [f"{SEG}_1000", f"{SEG}_2000"]
    assert len(_contents(split)) == 3  # the index and the two new frames, the 8 old ones gone


def test_make_synthetic_and_train_refuse_a_split_folder_of_other_files(tmp_path, capsys):
    config = default.get_config()
    config.input.update(dict(data_dir=str(tmp_path), val_frames=1))
    (tmp_path / "val").mkdir()
    (tmp_path / "val" / "results.csv").write_text("mine")
    argv = ["--split", "val", f"--config.input.data_dir={tmp_path}", "--config.input.val_frames=1",
            *TINY]
    err = _one_line_error(capsys, make_synthetic.main, argv)
    assert "val already holds results.csv" in err
    with pytest.raises(DatasetExistsError, match="val already holds results.csv"):
        inputs.open_split(config.input, "val")  # the trainer's first use of a split
    assert [p.name for p in (tmp_path / "val").iterdir()] == ["results.csv"]

    made = make_synthetic.main([*argv, "--overwrite"])["val"]
    assert len(made) == 1 and (tmp_path / "val" / "results.csv").read_text() == "mine"
    # Another split (here another seed) is replaced only with --overwrite.
    with pytest.raises(ValueError, match="made with another seed"):
        make_synthetic.main([*argv, "--config.input.val_seed=5"])
    remade = make_synthetic.main([*argv, "--config.input.val_seed=5", "--overwrite"])["val"]
    assert remade.info["seed"] == 5 and remade.frame_ids != made.frame_ids


def test_a_killed_write_leaves_no_dataset_and_the_next_write_goes_ahead(tmp_path):
    """A write killed (no cleanup runs) after two of four frames leaves only hidden temporary
    names: no dataset in an empty folder, the old dataset whole in a full one; the next write
    removes them."""
    kill = textwrap.dedent("""
        import os, sys
        from voxelkp_jax.data.frame import FrameRecord, write_dataset
        def frames():
            for i in range(4):
                if i == 2:
                    os._exit(9)
                yield FrameRecord.create(f"new{i}", [[i, 0, 0, 0, 0]])
        write_dataset(sys.argv[1], frames(), overwrite=True)
    """)
    empty, full = tmp_path / "empty", tmp_path / "full"
    write_dataset(full, _frames(3, "old"))
    before = _contents(full)
    for root in (empty, full):
        done = subprocess.run([sys.executable, "-c", kill, str(root)],
                              env={**os.environ, "PYTHONPATH": str(REPO)})
        assert done.returncode == 9
    assert os.listdir(empty) and all(name.startswith(".") for name in os.listdir(empty))
    with pytest.raises(FrameFileError, match="no dataset index"):
        Dataset(empty)
    assert {k: v for k, v in _contents(full).items() if not k.startswith(".")} == before
    assert Dataset(full).frame_ids == ["old0", "old1", "old2"]

    write_dataset(empty, _frames(2))  # leftovers are not "anything" a user has
    write_dataset(full, _frames(2), overwrite=True)
    for root in (empty, full):
        assert Dataset(root).frame_ids == ["f0", "f1"] and len(_contents(root)) == 3
        assert not any(name.startswith(".") for name in os.listdir(root))


# Row 8: counts are checked before anything is written.

@pytest.mark.parametrize("key, value", [("val_frames", 0), ("val_frames", -1),
                                        ("train_seed", -3), ("generator_workers", 0)])
def test_make_synthetic_checks_counts_before_writing(tmp_path, capsys, key, value):
    argv = [f"--config.input.data_dir={tmp_path / 'data'}", "--config.input.train_frames=1",
            *TINY, f"--config.input.{key}={value}"]
    err = _one_line_error(capsys, make_synthetic.main, argv)
    assert f"input.{key}" in err and f"{value}" in err and "integer" in err
    assert not (tmp_path / "data").exists()


@pytest.mark.parametrize("key, value", [("val_frames", 0), ("train_seed", -3),
                                        ("generator_workers", 0)])
def test_opening_splits_checks_counts_before_writing(tmp_path, key, value):
    """What `train` and `make_synthetic` open splits with: the training split is not written
    before the validation split's count is found wrong."""
    config = default.get_config()
    config.input.update({"data_dir": str(tmp_path / "data"), "train_frames": 1, key: value})
    with pytest.raises(ValueError, match=rf"input.{key} is {value}; it must be an integer of at "
                                         r"least \d"):
        inputs.open_splits(config.input)
    assert not (tmp_path / "data").exists()


def test_make_dataset_checks_its_counts_before_writing(tmp_path):
    config = default.get_config().input.synthetic
    with pytest.raises(ValueError, match="frames is 0; it must be an integer of at least 1"):
        inputs.make_dataset(str(tmp_path / "ds"), 0, 1, config)
    assert not (tmp_path / "ds").exists()


# Row 11: Waymo pages are checked against their checksums, ranges against a lidar's reach, and
# every read error names the file (named after its segment).

def _flip_bit(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x10
    path.write_bytes(bytes(data))


# The `lidar` file's row group holding laser 2 at timestamp 1000, a frame the converter reads (the
# first group holds timestamp 3000, which has no keypoint labels: its pages are never read).
READ_GROUP = 2


def _chunk(path: Path, column: str, group: int = READ_GROUP):
    """The metadata of `column`'s chunk in one row group of the file."""
    group = pq.ParquetFile(path).metadata.row_group(group)
    names = [group.column(j).path_in_schema for j in range(group.num_columns)]
    return group.column(next(j for j, n in enumerate(names) if n.startswith(column)))


def test_a_flipped_bit_in_a_lidar_page_fails_its_checksum(tmp_path, capsys):
    write_segment(tmp_path / "waymo")
    lidar = tmp_path / "waymo" / "validation" / "lidar" / f"{SEG}.parquet"
    chunk = _chunk(lidar, "[LiDARComponent].range_image_return1.values")
    # Inside the dictionary page's payload, which holds the range image values: unchecked, this
    # flip decodes to a point 4.2e10 m away.
    _flip_bit(lidar, chunk.dictionary_page_offset + 33)
    err = _one_line_error(capsys, convert_waymo.main,
                          ["--root", str(tmp_path / "waymo"), "--out", str(tmp_path / "out")])
    assert f"error: {lidar}: corrupt data in columns" in err and "CRC" in err
    assert "download this file of the segment again" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("component, column, group", [
    ("lidar", "key.frame_timestamp_micros", 0),  # read when the segment is opened
    ("lidar", "[LiDARComponent].range_image_return1.values", READ_GROUP),  # read frame by frame
    ("lidar_box", "[LiDARBoxComponent].box.heading", 0),  # a small file, read whole
])
def test_a_page_that_does_not_decode_names_its_file(tmp_path, capsys, component, column, group):
    write_segment(tmp_path / "waymo")
    path = tmp_path / "waymo" / "validation" / component / f"{SEG}.parquet"
    _flip_bit(path, _chunk(path, column, group).data_page_offset)  # the page header
    err = _one_line_error(capsys, convert_waymo.main,
                          ["--root", str(tmp_path / "waymo"), "--out", str(tmp_path / "out")])
    assert f"error: {path}: corrupt data in columns" in err and column in err


@pytest.mark.parametrize("channel, value", [(0, 2e11), (0, np.inf), (0, np.nan), (1, np.nan)])
def test_a_range_image_value_no_lidar_measures_is_an_error_naming_the_file(
        tmp_path, capsys, channel, value):
    def corrupt(images):
        image = images[1000, 2, 1][0]
        row, col = np.argwhere(image[..., 0] > 0)[0]
        image[row, col, channel] = value

    write_segment(tmp_path / "waymo", edit_images=corrupt)
    lidar = tmp_path / "waymo" / "validation" / "lidar" / f"{SEG}.parquet"
    err = _one_line_error(capsys, convert_waymo.main,
                          ["--root", str(tmp_path / "waymo"), "--out", str(tmp_path / "out")])
    assert f"error: {lidar}: laser 2 at timestamp 1000: 1 pixels of the range image hold a " \
           "non-finite value or a range beyond 300 m" in err
    assert not (tmp_path / "out").exists()


def test_a_corrupt_extrinsic_is_named_when_points_decode_far_away(tmp_path, capsys, monkeypatch):
    extrinsic, *rest = waymo_v2_segment.LASERS[2]
    extrinsic = extrinsic.copy()
    extrinsic[0, 3] = 2e5  # the range images stay in bounds: they are made through this extrinsic
    monkeypatch.setitem(waymo_v2_segment.LASERS, 2, (extrinsic, *rest))
    write_segment(tmp_path / "waymo")
    err = _one_line_error(capsys, convert_waymo.main,
                          ["--root", str(tmp_path / "waymo"), "--out", str(tmp_path / "out")])
    assert "laser 2 at timestamp 1000: a point decodes to 2e+05 m from the vehicle, beyond 400 m" \
        in err
    assert f"lidar_calibration/{SEG}.parquet is corrupt" in err


# Smaller item: a reader refuses a missing split rather than generating it.

def test_a_reader_refuses_a_missing_split_and_says_how_to_make_it(tmp_path):
    config = default.get_config()
    config.input.update(dict(data_dir=str(tmp_path / "data"), train_frames=1, val_frames=1))
    with pytest.raises(FrameFileError, match=r"data/train: no train split there \(input.data_dir "
                                             r"is .*relative to where the command runs\); make it "
                                             r"with `python -m experiments.make_synthetic"):
        inputs.open_splits(config.input, make_missing=False)
    assert not (tmp_path / "data").exists()
