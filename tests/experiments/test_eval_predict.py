"""`experiments.eval` and `experiments.predict` on the session's tiny run: the trainer's score
files, prediction files `experiments.score` reads to the same numbers, clouds in every input
format with their drops counted, and every kind of bad input in one line."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import cli, eval as eval_command, export, predict, score
from voxelkp_jax.data.frame import Dataset
from voxelkp_jax.evaluation.scoring import json_safe
from voxelkp_jax.metrics import read_prediction, read_prediction_dir
from voxelkp_jax.train.run_dir import load_config

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def val_frame(trained_run):
    return Dataset(Path(load_config(trained_run).input.data_dir) / "val")[0]


def test_eval_writes_what_score_reads(trained_run, tmp_path):
    workdir = tmp_path / "run"
    shutil.copytree(trained_run, workdir)
    trainers = workdir / "eval" / "predictions" / "old.json"  # the trainer's results stay
    trainers.parent.mkdir(parents=True)
    trainers.write_text("{}")
    results = eval_command.main(["--workdir", str(workdir)])
    assert trainers.read_text() == "{}"
    folder = workdir / "eval" / "step_2" / "val"
    result = results["model"]
    val = Path(load_config(workdir).input.data_dir) / "val"
    assert result["frames"] == len(Dataset(val)) == 2
    assert result["dropped"]["points_given"] > result["dropped"]["points_kept"] > 0

    scores = json.loads((folder / "scores.json").read_text())
    written = scores["model"]
    assert written["step"] == 2 and written["table"][-1]["part"] == "ALL"
    # The baseline, on the same frames, matches humans the untrained model misses.
    baseline = scores["baseline"]
    assert baseline["frames"] == 2 and baseline["step"] == 2
    assert baseline["metrics"]["COUNT/MATCHED"] == results["baseline"]["metrics"]["COUNT/MATCHED"]
    assert 0 < baseline["metrics"]["COUNT/MATCHED"] <= written["metrics"]["COUNT/FALSE_NEGATIVES"]
    assert re.search(r"^\| ALL +\|", (folder / "scores.md").read_text(), re.M)
    predictions = read_prediction_dir(folder / "predictions")
    assert sorted(predictions) == sorted(Dataset(val).frame_ids)
    # The untrained heads match nobody: every predicted human is a false positive.
    assert result["metrics"]["COUNT/FALSE_POSITIVES"] == sum(map(len, predictions.values())) > 0

    rescored = score.main(["--gt", str(val), "--pred", str(folder / "predictions"),
                           f"--config={workdir / 'config.json'}"])
    assert json_safe(rescored["metrics"]) == json_safe(result["metrics"])  # NaN as None


def test_predict_reads_every_format_and_counts_drops(trained_run, val_frame, tmp_path, capsys):
    points = val_frame.points
    inputs = tmp_path / "in"
    inputs.mkdir()
    xyz = points[:, :3].copy()
    xyz[:4] = np.nan
    np.save(inputs / "xyz.npy", xyz)
    np.savez(inputs / "full.npz", points=np.r_[points, [[500.0, 0, 0, 0, 0]]])
    points[:, :4].tofile(inputs / "kitti.bin")
    shutil.copy(Dataset(val_frame_root(trained_run)).path_of(val_frame.frame_id),
                inputs / "frame.npz")
    out = tmp_path / "out"
    rows = predict.main(["--workdir", str(trained_run), "--input", str(inputs), "--out", str(out)])
    by_input = {Path(row["input"]).name: row for row in rows}
    assert sorted(by_input) == ["frame.npz", "full.npz", "kitti.bin", "xyz.npy"]
    err = capsys.readouterr().err
    assert "xyz.npy: no intensity, elongation column; filled with 0" in err
    assert "kitti.bin: no elongation column; filled with 0" in err

    kept = by_input["kitti.bin"]["points_kept"]
    in_range = len(points) - by_input["kitti.bin"]["points_out_of_range"]
    assert by_input["xyz.npy"]["points_nonfinite"] == 4
    assert by_input["xyz.npy"]["points_given"] == len(points)
    assert by_input["full.npz"]["points_out_of_range"] == len(points) - in_range + 1
    assert by_input["full.npz"]["points_kept"] == by_input["frame.npz"]["points_kept"] == kept
    assert by_input["frame.npz"]["frame_id"] == val_frame.frame_id
    for row in rows:
        prediction = read_prediction(row["prediction"])
        assert prediction.frame_id == row["frame_id"] and len(prediction) == row["humans"] > 0
        assert Path(row["png"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / predict.SUMMARY_FILE).read_text()) == rows

    points.tofile(tmp_path / "five.bin")
    [five] = predict.main(["--workdir", str(trained_run), "--input", str(tmp_path / "five.bin"),
                           "--out", str(tmp_path / "five"), "--bin-columns", "5", "--no-png"])
    assert five["points_kept"] == by_input["frame.npz"]["points_kept"] and "png" not in five
    assert five["humans"] == by_input["frame.npz"]["humans"]
    assert sorted(p.name for p in (tmp_path / "five").iterdir()) == ["five.json", "summary.json"]

    val = val_frame_root(trained_run)
    dataset_rows = predict.main(["--workdir", str(trained_run), "--input", str(val), "--out",
                                 str(tmp_path / "dataset"), "--no-png"])
    assert [row["frame_id"] for row in dataset_rows] == Dataset(val).frame_ids


def val_frame_root(trained_run) -> Path:
    return Path(load_config(trained_run).input.data_dir) / "val"


def _bad_inputs(folder: Path, val_points: np.ndarray) -> dict[str, tuple[Path, str]]:
    """name -> (input path, expected words of the error)."""
    good = folder / "good.npy"
    np.save(good, val_points[:, :3])
    cases = {"missing": (folder / "nope.npy", "no such file or folder")}
    truncated = folder / "truncated.npy"
    truncated.write_bytes(good.read_bytes()[:200])
    cases["truncated npy"] = (truncated, "not a valid .npy point cloud: unreadable or truncated")
    bin_file = folder / "odd.bin"
    bin_file.write_bytes(np.zeros(10, np.float32).tobytes()[:38])
    cases["truncated bin"] = (bin_file, "not a whole number of float32 rows")
    for name, array, words in [
        ("wide", np.zeros((5, 6), np.float32), "shape [5, 6]"),
        ("flat", np.zeros(5, np.float32), "shape [5]"),
        ("ints", np.zeros((5, 3), np.int32), "dtype int32"),
        ("empty", np.zeros((0, 3), np.float32), "the cloud is empty"),
        ("all nan", np.full((5, 3), np.nan, np.float32), "every one of its 5 rows"),
        ("far away", np.full((5, 3), 900.0, np.float32), "all 5 finite points lie outside"),
    ]:
        np.save(folder / f"{name.replace(' ', '_')}.npy", array)
        cases[name] = (folder / f"{name.replace(' ', '_')}.npy", words)
    two = folder / "two.npz"
    np.savez(two, a=np.zeros((3, 3)), b=np.zeros((3, 3)))
    cases["two arrays"] = (two, "holds arrays ['a', 'b']")
    text = folder / "cloud.txt"
    text.write_text("1 2 3")
    cases["text"] = (text, "not a point-cloud file")
    (folder / "nothing").mkdir()
    cases["empty folder"] = (folder / "nothing", "no .npy, .npz, .bin files")
    return cases


def test_bad_inputs_fail_in_one_line(trained_run, val_frame, tmp_path, capsys):
    cases = _bad_inputs(tmp_path, val_frame.points)
    for name, (path, words) in cases.items():
        with pytest.raises(SystemExit) as exit_info:
            cli.run(predict.main, ["--workdir", str(trained_run), "--input", str(path),
                                   "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err
        assert exit_info.value.code == cli.EXIT_USER_ERROR, name
        assert err.count("\n") == 1 and "Traceback" not in err, (name, err)
        assert f": error: {path}" in err and words in err, (name, err)
    assert not (tmp_path / "out").exists()


def test_commands_refuse_a_folder_without_a_run(tmp_path, capsys):
    done = subprocess.run([sys.executable, "-m", "experiments.eval", "--workdir", str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "eval: error: " in done.stderr and "is not a run folder" in done.stderr
    np.save(tmp_path / "x.npy", np.zeros((3, 3), np.float32))
    for command, argv in ((predict, ["--input", str(tmp_path / "x.npy")]),
                          (export, ["--out", str(tmp_path / "m.bin")])):
        with pytest.raises(SystemExit) as exit_info:
            cli.run(command.main, ["--workdir", str(tmp_path), *argv])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and err.count("\n") == 1, err
        assert "is not a run folder" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.npy"]


def test_settings_of_the_trained_network_stay(trained_run, tmp_path, capsys):
    np.save(tmp_path / "x.npy", np.zeros((3, 3), np.float32))
    with pytest.raises(SystemExit) as exit_info:
        cli.run(predict.main, ["--workdir", str(trained_run), "--input", str(tmp_path / "x.npy"),
                               "--config.model.stage_channels=(4,4,4,4)"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1, err
    assert "--config.model.stage_channels would change the trained network" in err


def test_eval_runs_on_a_converted_waymo_segment(trained_run, tmp_path):
    from experiments import convert_waymo
    from support.waymo_v2_segment import write_segment

    write_segment(tmp_path / "waymo")
    converted = tmp_path / "converted"
    convert_waymo.main(["--root", str(tmp_path / "waymo"), "--split", "validation", "--out",
                        str(converted)])
    workdir = tmp_path / "run"
    shutil.copytree(trained_run, workdir)
    results = eval_command.main(["--workdir", str(workdir), "--data", str(converted),
                                 "--config.eval.matcher=box_iou", "--no-baseline"])
    assert list(results) == ["model"]
    folder = workdir / "eval" / "step_2" / "converted"
    assert list(json.loads((folder / "scores.json").read_text())) == ["model"]
    result = results["model"]
    frames = Dataset(converted)
    assert result["frames"] == len(frames) == 2 and result["metrics"]["MATCHER"] == "box_iou"
    dropped = result["dropped"]
    # Every point given to the model is kept or counted under exactly one reason.
    reasons = ("points_nonfinite", "points_out_of_range", "points_over_capacity",
               "points_over_voxel_limit", "points_in_dropped_voxels")
    assert dropped["points_given"] == dropped["points_kept"] + sum(dropped[k] for k in reasons)
    assert dropped["points_out_of_range"] > 0 and dropped["points_kept"] > 0
    assert sorted(read_prediction_dir(folder / "predictions")) == frames.frame_ids
