"""Every command meets bad input with one line on stderr and a non-zero status, never a traceback.

One case per command runs as `python -m experiments.NAME` (the `__main__` wiring); the other cases
call `cli.run(NAME.main, argv)` in this process, the same path without the interpreter start.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import (
    cli,
    convert_waymo,
    crop_task,
    make_synthetic,
    plot_curve,
    probe,
    score,
    show_frame,
    synthetic_report,
)
from experiments.bench import (
    gpu as bench_gpu,
    model as bench_model,
    objectives as bench_objectives,
    sparse as bench_sparse,
    step_compare as bench_step_compare,
    train as bench_train,
)
from support.waymo_v2_segment import SEG, write_segment

ROOT = Path(__file__).resolve().parents[2]


def _run_command(name: str, argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", f"experiments.{name}", *argv], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120)


def _assert_one_line_error(status: int, err: str, expected: str) -> None:
    assert status != 0, err
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert "Traceback" not in err and ": error: " in err and expected in err, err


@pytest.fixture(scope="module")
def places(tmp_path_factory):
    """Waymo roots with one good and one corrupt segment, an empty root, a plain file and a tiny
    dataset; no test changes them."""
    tmp_path = tmp_path_factory.mktemp("places")
    write_segment(tmp_path / "waymo")
    write_segment(tmp_path / "corrupt")
    path = tmp_path / "corrupt" / "validation" / "lidar_box" / f"{SEG}.parquet"
    path.write_bytes(path.read_bytes()[:100])
    (tmp_path / "empty").mkdir()
    (tmp_path / "a_file").write_text("not a folder")
    make_synthetic.main(["--split", "val", f"--config.input.data_dir={tmp_path}",
                         "--config.input.val_frames=1",
                         "--config.input.synthetic.num_humans=(1, 1)",
                         "--config.input.synthetic.lidar.num_azimuths=200"])
    (tmp_path / "val").rename(tmp_path / "ds")
    (tmp_path / "pred").mkdir()
    (tmp_path / "not_json.json").write_text("{")
    return tmp_path


@pytest.mark.parametrize("name, argv, expected", [
    ("convert_waymo", ["--root", "corrupt", "--out", "o"], "lidar_box/"),
    ("make_synthetic", ["--config.input.data_dir=a_file"], "a_file is a file"),
    ("show_frame", ["--data", "ds", "--out", "f.png", "--dpi", "0"], "flag --dpi"),
    ("score", ["--gt", "ds", "--pred", "pred", "--out", "a_file/scores"], "a_file is a file"),
    ("synthetic_report", ["--frames", "0"], "flag --frames"),
    ("bench.sparse", ["--repeats", "0"], "flag --repeats"),
    ("bench.model", ["--batch", "0"], "flag --batch=0"),
    ("bench.objectives", ["--objects", "0"], "flag --objects=0"),
])
def test_command_prints_one_line(places, name, argv, expected):
    done = _run_command(name, argv, places)
    _assert_one_line_error(done.returncode, done.stderr, f"{name}: error: ")
    assert expected in done.stderr


def test_debug_shows_the_traceback(places):
    done = _run_command("convert_waymo", ["--root", "empty", "--out", "o", "--debug"], places)
    assert done.returncode != 0 and "Traceback" in done.stderr and "WaymoFileError" in done.stderr


@pytest.mark.parametrize("command, argv, expected", [
    (convert_waymo, ["--root", "empty", "--out", "o"], "empty/validation/lidar: no such folder"),
    (convert_waymo, ["--root", "missing", "--out", "o"], "no such folder"),
    (convert_waymo, ["--root", "waymo", "--out", "o", "--segments", "0"], "positive integer"),
    (convert_waymo, ["--root", "waymo", "--out", "o", "--segments", "-1"], "positive integer"),
    (convert_waymo, ["--root", "waymo", "--out", "o", "--config.input.waymo.lasers=(1, 9)"],
     "config: input.waymo.lasers each must be one of (1, 2, 3, 4, 5) (got 9)"),
    (convert_waymo, ["--root", "waymo", "--out", "o", "--config.input.waymo.returns=(3,)"],
     "config: input.waymo.returns each must be one of (1, 2) (got 3)"),
    (convert_waymo, ["--root", "waymo", "--out", "o", "--config=nope.py"],
     "flag --config=nope.py: no such file"),
    (convert_waymo, ["--root", "waymo", "--out", "a_file"], "a_file exists and is not a folder"),
    (make_synthetic, ["--config.input.data_dir=a_file/ds"], "a_file is a file"),
    (make_synthetic, ["--config=not_json.json"], "not_json.json is not JSON"),
    (make_synthetic, ["--config=nope.json"], "nope.json: no such file"),
    (make_synthetic, ["--config.input.data_dir=x", "--config.input.dataset=folder"],
     "input.dataset is 'folder'"),
    (make_synthetic, ["--config.input.data_dir=x", "--config.input.train_frame=1"],
     "unknown setting config.input.train_frame; did you mean config.input.train_frames?"),
    (make_synthetic, ["--config.input.data_dir=x", "--config.input.train_frames=x"],
     "flag --config.input.train_frames=x"),
    (show_frame, ["--data", "ds", "--out", "a_file/f.png"], "a_file is a file"),
    (show_frame, ["--data", "ds", "--out", "f.png", "--closeups", "-1"], "flag --closeups"),
    (show_frame, ["--data", "ds", "--out", "f.png", "--extent", "-5"], "flag --extent"),
    (show_frame, ["--data", "ds", "--out", "f.png", "--index", "3"], "the dataset has 1 frames"),
    (show_frame, ["--data", "empty", "--out", "f.png"], "no dataset index"),
    (score, ["--gt", "ds", "--pred", "pred", "--out", "a_file"], "exists and is not a folder"),
    (score, ["--gt", "ds", "--pred", "pred", "--json", "a_file/s.json"], "a_file is a file"),
    (score, ["--gt", "ds", "--pred", "pred", "--config.eval.pem_penalty=-1"],
     "config: eval.pem_penalty must be a number >= 0 (got -1.0)"),
    (score, ["--gt", "ds", "--pred", "pred", "--config.eval.iou_threshold=0"],
     "config: eval.iou_threshold must be a number > 0 and <= 1 (got 0.0)"),
    (score, ["--gt", "ds", "--pred", "pred", "--config.eval.pck_thresholds=(0.1, -1)"],
     "config: eval.pck_thresholds each must be a number > 0 (got -1)"),
    (score, ["--gt", "ds", "--pred", "pred", "--config.eval.matcher=nearest"],
     "config: eval.matcher must be one of ('mean_error', 'box_iou') (got 'nearest')"),
    (synthetic_report, ["--json", "a_file/r.json"], "a_file is a file"),
    (bench_sparse, ["--json", "a_file/r.json"], "a_file is a file"),
    (bench_train, ["--operations", "--steps=0"], "--operations profiles the timed steps"),
    (bench_step_compare, [], "give at least one --variant"),
    (bench_step_compare, ["--variant=model.ssk_large_kernel"], "space-separated KEY=VALUE"),
    (bench_step_compare, ["--variant=model.ssk_large_kernl=3"],
     "unknown setting config.model.ssk_large_kernl; did you mean config.model.ssk_large_kernel?"),
    (bench_step_compare, ["--variant=model.ssk_large_kernel=4"],
     "model.ssk_large_kernel must be an odd integer >= 1 (got 4)"),
])
def test_bad_input_is_one_line(places, monkeypatch, capsys, command, argv, expected):
    monkeypatch.chdir(places)
    with pytest.raises(SystemExit) as exit_info:
        cli.run(command.main, argv)
    _assert_one_line_error(exit_info.value.code, capsys.readouterr().err, expected)
    assert not (places / "o").exists() and not (places / "x").exists()


def test_corrupt_parquet_is_one_line(places, monkeypatch, capsys):
    monkeypatch.chdir(places)
    with pytest.raises(SystemExit) as exit_info:
        cli.run(convert_waymo.main, ["--root", "corrupt", "--out", "o"])
    _assert_one_line_error(exit_info.value.code, capsys.readouterr().err,
                           "not a readable Parquet file")


def test_bench_model_checks_its_json_path_first(places, monkeypatch, capsys):
    monkeypatch.chdir(places)
    monkeypatch.setattr(bench_model, "benchmark", pytest.fail)
    with pytest.raises(SystemExit) as exit_info:
        cli.run(bench_model.main, ["--json=a_file/r.json"])
    _assert_one_line_error(exit_info.value.code, capsys.readouterr().err, "a_file is a file")


@pytest.mark.parametrize("command, argv", [
    (plot_curve, ["--workdir", "empty", "--out"]),
    (probe, ["--workdir", "empty", "--out"]),
    (crop_task, ["--out"]),
    (synthetic_report, ["--json"]),
    (convert_waymo, ["--root", "waymo", "--out", "new_dataset", "--json"]),
    (bench_sparse, ["--json"]),
    (bench_model, ["--json"]),
    (bench_objectives, ["--json"]),
    (bench_train, ["--json"]),
    (bench_step_compare, ["--variant=train.seed=1", "--json"]),
    (bench_gpu, ["--out"]),
])
def test_an_existing_output_file_is_replaced_only_with_overwrite(places, monkeypatch, capsys,
                                                                 tmp_path, command, argv):
    # Refused before any work: the file is the user's until they say otherwise.
    monkeypatch.chdir(places)
    mine = tmp_path / "mine.out"
    mine.write_text("mine")
    with pytest.raises(SystemExit) as exit_info:
        cli.run(command.main, [*argv, str(mine)])
    _assert_one_line_error(exit_info.value.code, capsys.readouterr().err,
                           f"{mine} exists; give --overwrite to replace it")
    assert mine.read_text() == "mine" and not (places / "new_dataset").exists()
