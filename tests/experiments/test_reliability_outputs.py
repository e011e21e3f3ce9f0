"""Nothing a user has is lost to a command's outputs (issue 23, rows 3, 5 and 12 and the smaller
items): eval keeps the trainer's results and writes each step and dataset into a folder of its
own, whole; outputs never land on inputs or on a run's own files, and replace an existing file
only with --overwrite, checked before the checkpoint is restored; every prediction folder holds
one file per frame and exactly one run's predictions; bad clouds and empty prediction folders
fail in one line."""

import dataclasses
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from experiments import cli, eval as eval_command, export, predict, score, show_frame
from voxelkp_jax.data.clouds import CloudFileError, read_cloud
from voxelkp_jax.data.frame import Dataset, write_dataset
from voxelkp_jax.metrics import (
    FramePrediction,
    PredictionFileError,
    PredictionFolder,
    prediction_filename,
    read_prediction_dir,
)
from voxelkp_jax.train.run_dir import load_config


@pytest.fixture
def workdir(trained_run, tmp_path):
    """A copy of the tiny run, with the trainer's final results as sentinels."""
    root = tmp_path / "run"
    shutil.copytree(trained_run, root)
    (root / "eval" / "predictions").mkdir(parents=True)
    for name in ("scores.json", "scores.md", "predictions/val.json"):
        (root / "eval" / name).write_text(f"the trainer's {name}")
    return root


def trainers_results(workdir: Path) -> dict[str, str]:
    return {str(p.relative_to(workdir)): p.read_text()
            for p in sorted((workdir / "eval").glob("*")) + sorted(
                (workdir / "eval" / "predictions").glob("*")) if p.is_file()}


def val_split(run: Path) -> Dataset:
    return Dataset(Path(load_config(run).input.data_dir) / "val")


def fails_in_one_line(capsys, main, argv) -> str:
    with pytest.raises(SystemExit) as exit_info:
        cli.run(main, argv)
    err = capsys.readouterr().err
    lines = err.splitlines()  # progress bars before the error
    assert exit_info.value.code == cli.EXIT_USER_ERROR, err
    assert ": error: " in lines[-1] and err.count(": error: ") == 1, err
    assert "Traceback" not in err, err
    return lines[-1]


@pytest.mark.slow  # eval or predict runs the model
def test_eval_writes_each_step_and_dataset_apart_and_whole(workdir, tmp_path, capsys):
    trainers = trainers_results(workdir)
    val = val_split(workdir)
    # A dataset whose second frame is truncated: the eval fails after predicting the first.
    bad = tmp_path / "bad"
    shutil.copytree(val.root, bad)
    second = Dataset(bad).path_of(val.frame_ids[1])
    second.write_bytes(second.read_bytes()[:100])
    fails_in_one_line(capsys, eval_command.main,
                      ["--workdir", str(workdir), "--data", str(bad), "--no-baseline"])
    assert trainers_results(workdir) == trainers
    assert list((workdir / "eval" / "step_2").iterdir()) == []  # no half-written result

    eval_command.main(["--workdir", str(workdir), "--step", "2", "--no-baseline"])
    folder = workdir / "eval" / "step_2" / "val"
    assert trainers_results(workdir) == trainers
    assert sorted(p.name for p in folder.iterdir()) == ["predictions", "scores.json",
                                                        "scores.md"]
    assert json.loads((folder / "scores.json").read_text())["model"]["data"] == str(
        val.root.resolve())
    # The same eval again replaces its own folder, and nothing else.
    (folder / "mine.txt").write_text("from the earlier eval")
    eval_command.main(["--workdir", str(workdir), "--no-baseline",
                       "--config.decode.score_threshold=0.5"])
    assert not (folder / "mine.txt").exists() and trainers_results(workdir) == trainers
    recorded = json.loads((folder / "scores.json").read_text())["model"]
    assert recorded["config_overrides"] == ["--config.decode.score_threshold=0.5"]
    assert sorted(p.name for p in (workdir / "eval" / "step_2").iterdir()) == ["val"]

    # Another dataset that is also called "val" needs a name of its own.
    other = tmp_path / "elsewhere" / "val"
    shutil.copytree(val.root, other)
    err = fails_in_one_line(capsys, eval_command.main,
                            ["--workdir", str(workdir), "--data", str(other), "--no-baseline"])
    assert f"{folder} holds the results of {val.root.resolve()}" in err and "--name" in err
    eval_command.main(["--workdir", str(workdir), "--data", str(other), "--name", "copy",
                       "--no-baseline"])
    assert sorted(p.name for p in (workdir / "eval" / "step_2").iterdir()) == ["copy", "val"]
    assert trainers_results(workdir) == trainers


@pytest.mark.slow  # eval or predict runs the model
def test_frame_ids_that_shared_a_file_name_get_one_file_each(trained_run, tmp_path):
    assert prediction_filename("p/q") != prediction_filename("p_q")
    assert prediction_filename("summary") != "summary.json"
    frames = [dataclasses.replace(frame, frame_id=frame_id)
              for frame, frame_id in zip(val_split(trained_run), ("p/q", "p_q"), strict=True)]
    data = write_dataset(tmp_path / "ids", frames).root
    workdir = tmp_path / "run"
    shutil.copytree(trained_run, workdir)
    result = eval_command.main(["--workdir", str(workdir), "--data", str(data),
                                "--no-baseline"])["model"]
    written = read_prediction_dir(workdir / "eval" / "step_2" / "ids" / "predictions")
    assert result["frames"] == 2 and sorted(written) == ["p/q", "p_q"]

    rows = predict.main(["--workdir", str(workdir), "--input", str(data), "--out",
                         str(tmp_path / "predicted"), "--no-png"])
    assert sorted(Path(row["prediction"]).name for row in rows) == ["p%2Fq.json", "p_q.json"]
    # predict's folder, summary.json and all, is what score reads.
    rescored = score.main(["--gt", str(data), "--pred", str(tmp_path / "predicted"),
                           f"--config={workdir / 'config.json'}"])
    assert rescored["frames"] == 2 and rescored["frames_without_predictions"] == 0


def test_validation_writes_one_file_per_frame_and_the_folder_whole(trained_run, tmp_path):
    from voxelkp_jax import build
    from voxelkp_jax.evaluation.validation import Validator

    config = load_config(trained_run)
    frames = [dataclasses.replace(frame, frame_id=frame_id)
              for frame, frame_id in zip(val_split(trained_run), ("p/q", "p_q"), strict=True)]
    source = write_dataset(tmp_path / "ids", frames)
    validator = Validator(config, build.head_grid(config), source, build.batcher(config))
    validator.predictions = lambda variables: {  # the network is predictor's to test
        frame.frame_id: _prediction(frame.frame_id) for frame in frames}
    folder = tmp_path / "eval" / "predictions"
    folder.mkdir(parents=True)
    (folder / "stale.json").write_text("{}")
    result = validator(SimpleNamespace(params={}, batch_stats={}), folder)
    assert result["frames"] == 2
    assert sorted(read_prediction_dir(folder)) == ["p/q", "p_q"]  # the stale file went too
    assert sorted(p.name for p in folder.parent.iterdir()) == ["predictions"]


def _prediction(frame_id: str) -> FramePrediction:
    return FramePrediction(frame_id, np.array([[0, 0, 0, 1, 1, 2, 0.0]]), np.ones(1),
                           np.zeros((1, 14, 3)), np.full((1, 14), 2, np.int8))


def test_a_prediction_folder_refuses_ids_sharing_a_file(tmp_path):
    folder = PredictionFolder(tmp_path)
    folder.write(_prediction("Seg_1"), "a.npy")
    with pytest.raises(PredictionFileError, match=r"frame 'seg_1' of b.npy and frame 'Seg_1' "
                                                  r"of a.npy would share the prediction file"):
        folder.write(_prediction("seg_1"), "b.npy")
    assert [p.name for p in tmp_path.iterdir()] == ["Seg_1.json"]


def test_outputs_never_land_on_a_runs_files_checked_before_the_restore(workdir, tmp_path,
                                                                       capsys):
    config = (workdir / "config.json").read_text()
    shutil.rmtree(workdir / "checkpoints")  # a restore would fail: the refusals come first
    for out in ("config", "checkpoints/x", "eval/model", ".train.lock"):
        err = fails_in_one_line(capsys, export.main,
                                ["--workdir", str(workdir), "--out", str(workdir / out),
                                 "--overwrite"])
        assert f"would land on the run folder {workdir.resolve()}'s own" in err, err
    assert (workdir / "config.json").read_text() == config
    assert not (workdir / "config").exists() and not (workdir / "checkpoints").exists()

    (workdir / "model.bin.json").write_text("mine")
    err = fails_in_one_line(capsys, export.main,
                            ["--workdir", str(workdir), "--out", str(workdir / "model.bin")])
    assert f"{workdir / 'model.bin.json'} exists; give --overwrite" in err
    (workdir / "eval.bin").write_text("a file where eval's folder goes")
    shutil.move(workdir / "eval", tmp_path / "moved")
    shutil.move(workdir / "eval.bin", workdir / "eval")
    err = fails_in_one_line(capsys, eval_command.main, ["--workdir", str(workdir)])
    assert f"{workdir / 'eval'} exists and is not a folder" in err

    clouds = tmp_path / "clouds"
    clouds.mkdir()
    np.save(clouds / "a.npy", np.zeros((3, 3), np.float32))
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("mine")
    for out, words in ((tmp_path / "taken", "is not empty; give --overwrite"),
                       (clouds / "out", f"lies inside the input {clouds}"),
                       (workdir / "tensorboard" / "p", "would land on the run folder")):
        err = fails_in_one_line(capsys, predict.main, ["--workdir", str(workdir), "--input",
                                                       str(clouds), "--out", str(out)])
        assert words in err, err
    assert (tmp_path / "taken" / "notes.txt").read_text() == "mine"


def test_files_are_replaced_only_when_asked_and_never_an_input(trained_run, tmp_path, capsys):
    val = val_split(trained_run)
    png = tmp_path / "frame.png"
    png.write_text("mine")
    shown = ["--data", str(val.root), "--closeups", "0", "--dpi", "20", "--out", str(png)]
    err = fails_in_one_line(capsys, show_frame.main, shown)
    assert f"{png} exists; give --overwrite" in err and png.read_text() == "mine"
    show_frame.main([*shown, "--overwrite"])
    assert png.read_bytes()[:4] == b"\x89PNG"
    index = (val.root / "index.json").read_text()
    err = fails_in_one_line(capsys, show_frame.main,
                            [*shown[:-1], str(val.root / "index.json"), "--overwrite"])
    assert f"lies inside the input {val.root}" in err
    assert (val.root / "index.json").read_text() == index

    pred = tmp_path / "pred"
    PredictionFolder(pred).write(_prediction(val.frame_ids[0]))
    scored = ["--gt", str(val.root), "--pred", str(pred), f"--config={trained_run}/config.json"]
    (tmp_path / "scores.json").write_text("mine")
    err = fails_in_one_line(capsys, score.main, [*scored, "--json", str(tmp_path / "scores.json")])
    assert "scores.json exists; give --overwrite" in err
    assert (tmp_path / "scores.json").read_text() == "mine"
    score.main([*scored, "--json", str(tmp_path / "scores.json"), "--overwrite"])
    assert json.loads((tmp_path / "scores.json").read_text())["frames"] == 2
    for argv, words in ((["--json", str(pred / "x.json")], f"lies inside the input {pred}"),
                        (["--out", str(trained_run / "eval")], "would land on the run folder")):
        err = fails_in_one_line(capsys, score.main, [*scored, *argv, "--overwrite"])
        assert words in err, err
    assert sorted(p.name for p in pred.iterdir()) == [prediction_filename(val.frame_ids[0])]

    empty = tmp_path / "empty"
    empty.mkdir()
    err = fails_in_one_line(capsys, score.main, [*scored[:2], "--pred", str(empty),
                                                 *scored[4:]])
    assert f"{empty}: holds no prediction files" in err


@pytest.mark.slow  # eval or predict runs the model
def test_predict_folder_holds_exactly_one_runs_outputs(trained_run, tmp_path, capsys):
    points = val_split(trained_run)[0].points
    first, second = tmp_path / "first", tmp_path / "second"
    for folder, names in ((first, ("a", "b")), (second, ("b", "c"))):
        folder.mkdir()
        for name in names:
            np.save(folder / f"{name}.npy", points)
    out = tmp_path / "out"
    run = ["--workdir", str(trained_run), "--out", str(out)]
    predict.main([*run, "--input", str(first)])
    assert sorted(p.name for p in out.iterdir()) == ["a.json", "a.png", "b.json", "b.png",
                                                     "summary.json"]
    err = fails_in_one_line(capsys, predict.main, [*run, "--input", str(second)])
    assert f"--out {out} is not empty; give --overwrite" in err
    predict.main([*run, "--input", str(second), "--overwrite", "--no-png"])
    assert sorted(p.name for p in out.iterdir()) == ["b.json", "c.json", "summary.json"]
    (out / "notes.txt").write_text("mine")
    err = fails_in_one_line(capsys, predict.main, [*run, "--input", str(first), "--overwrite"])
    assert "holds 'notes.txt', which its summary.json does not list" in err
    assert sorted(p.name for p in out.iterdir()) == ["b.json", "c.json", "notes.txt",
                                                     "summary.json"]


@pytest.mark.slow  # eval or predict runs the model
def test_predict_drops_float32_overflow_and_lists_what_it_did(trained_run, tmp_path, capsys):
    points = val_split(trained_run)[0].points.astype(np.float64)
    clouds = tmp_path / "clouds"
    clouds.mkdir()
    huge = points.copy()
    huge[:3, 0] = [1e39, -1e39, 4e38]  # finite in float64, infinite in float32
    np.save(clouds / "a_huge.npy", huge)
    np.save(clouds / "b_far.npy", np.full((5, 3), 900.0))
    np.save(clouds / "c_fine.npy", points)
    out = tmp_path / "out"
    err = fails_in_one_line(capsys, predict.main, ["--workdir", str(trained_run), "--input",
                                                   str(clouds), "--out", str(out), "--no-png"])
    assert "b_far.npy: all 5 finite points lie outside" in err
    [row] = json.loads((out / "summary.json").read_text())  # the input done before the bad one
    assert Path(row["input"]).name == "a_huge.npy" and row["points_nonfinite"] == 3
    assert row["points_given"] == len(points)
    assert sorted(p.name for p in out.iterdir()) == ["a_huge.json", "summary.json"]


def test_a_garbage_npy_is_named_without_numpys_advice(tmp_path):
    for name, content in (("garbage.npy", b"\x80\x04 not an array"), ("empty.npz", b""),
                          ("text.npz", b"hello")):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(CloudFileError) as error:
            read_cloud(tmp_path / name)
        suffix = Path(name).suffix
        assert str(error.value).startswith(f"{tmp_path / name} is not a valid {suffix} point "
                                           f"cloud (no {suffix} header")
        assert "pickle" not in str(error.value)


def test_eval_refuses_a_missing_split_instead_of_generating_it(workdir, tmp_path, capsys):
    absent = tmp_path / "absent"
    line = fails_in_one_line(capsys, eval_command.main, [
        "--workdir", str(workdir), f"--config.input.data_dir={absent}"])
    assert "make_synthetic" in line, line
    assert not absent.exists()
