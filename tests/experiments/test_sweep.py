"""`python -m experiments.sweep` end to end on the tiny config: two runs of six steps and their
table, a rerun that trains nothing, an unfinished run resumed, a failing run reported, and the
checks that fail before anything trains. No fixture shares a trained sweep between tests: under
pytest-xdist each worker would train it again."""

import fcntl
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import voxelkp_jax
from experiments.code_version import code_version, package_version
from experiments.sweep_file import SweepFileError, load_sweep
from experiments.sweep_runs import SweepRunError, error_line, run_state, train, trainer_env
from experiments.sweep_table import (
    METRICS,
    baseline_rows,
    config_hash,
    format_markdown,
    result_row,
    switch_keys,
)
from voxelkp_jax.train.metric_log import read_metrics

ROOT = Path(__file__).resolve().parents[2]
CONFIG = "tests/configs/tiny_train.py"
# tests/configs/tiny_train.py's own: the runs then compile the programs tests/experiments/
# test_train.py's runs do (the learning-rate schedule is part of the step), and the compilation
# cache serves whichever test comes second.
NUM_STEPS, CHECKPOINT_EVERY = 6, 2


@pytest.fixture(autouse=True)
def in_checkout(monkeypatch):
    """Sweep files name their base config relative to the folder the sweep runs in."""
    monkeypatch.chdir(ROOT)


def _env() -> dict:
    cache = os.environ.get("VOXELKP_JAX_CACHE", str(ROOT / ".jax_cache"))
    return {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu",
            "JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5"}


def _write_sweep(path: Path, runs: dict, data_dir: Path) -> Path:
    overrides = {"train.num_steps": NUM_STEPS, "train.checkpoint_every": CHECKPOINT_EVERY,
                 "input.data_dir": str(data_dir)}
    path.write_text(f"def get_sweep():\n    return dict(base={CONFIG!r}, caption='Tiny runs.', "
                    f"overrides={overrides!r}, runs={runs!r},\n"
                    "                columns={'eval.matcher': 'matcher'})\n")
    return path


def _sweep(sweep_file: Path, workdir: Path, timeout=900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "experiments.sweep", f"--sweep={sweep_file}",
                           f"--workdir={workdir}"], cwd=ROOT, env=_env(), capture_output=True,
                          text=True, timeout=timeout)


def _launches(workdir: Path) -> list[dict]:
    return json.loads((workdir / "sweep_run.json").read_text())["launches"]


def _check_table(workdir: Path, stdout: str) -> dict:
    table = json.loads((workdir / "tiny.json").read_text())
    assert table["switches"] == ["eval.matcher"]
    rows = table["rows"]
    assert [row["run"] for row in rows] == ["mean_error", "box_iou"]
    assert [row["switches"] for row in rows] == [{"eval.matcher": "mean_error"},
                                                 {"eval.matcher": "box_iou"}]
    for row in rows:
        run = workdir / row["run"]
        scores = json.loads((run / "eval" / "scores.json").read_text())["model"]
        assert row["status"] == "finished" and row["step"] == NUM_STEPS == scores["step"]
        assert row["metrics"]["PEM/ALL"] == pytest.approx(scores["metrics"]["PEM/ALL"])
        assert row["metrics"].keys() >= {"MPJPE/HEAD", "MPJPE/ANKLES", "MPJPE/ALL", "OKS/ALL AP"}
        stored = json.loads((run / "config.json").read_text())
        assert row["config_hash"] == config_hash(stored)
        assert row["seed"] == stored["train"]["seed"] == 0
        assert row["code_version"] == code_version()
        assert stored["eval"]["matcher"] == row["switches"]["eval.matcher"]
        assert stored["train"]["num_steps"] == NUM_STEPS
    assert rows[0]["config_hash"] != rows[1]["config_hash"]
    markdown = (workdir / "tiny.md").read_text()
    assert "| matcher " in markdown and "| MPJPE head " in markdown and "| PEM all " in markdown
    assert markdown in stdout
    return table


def test_a_sweep_tabulates_resumes_an_unfinished_run_and_skips_finished_ones(tmp_path):
    # Two runs that differ in one switch, the matcher: one compile serves both.
    sweep_file = _write_sweep(tmp_path / "tiny.py", {"mean_error": {},
                                                     "box_iou": {"eval.matcher": "box_iou"}},
                              tmp_path / "data")
    workdir = tmp_path / "runs"
    first = _sweep(sweep_file, workdir)
    assert first.returncode == 0, first.stderr[-3000:]
    table = _check_table(workdir, first.stdout)

    # What a kill of box_iou after its next-to-last checkpoint leaves: no final checkpoint, no
    # scores. The rerun resumes it from there and leaves the finished run alone.
    unfinished = workdir / "box_iou"
    (unfinished / "eval" / "scores.json").unlink()
    shutil.rmtree(unfinished / "checkpoints" / str(NUM_STEPS))
    log = (workdir / "mean_error" / "stderr.log").read_bytes()
    resumed = _sweep(sweep_file, workdir)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    last_kept = NUM_STEPS - CHECKPOINT_EVERY
    assert f"box_iou: resuming from checkpoint {last_kept}" in resumed.stdout
    assert resumed.stdout.count("finished, skipped") == 1
    assert [launch["resumed_from"] for launch in _launches(unfinished)] == [None, last_kept]
    assert [r["step"] for r in read_metrics(unfinished) if r["split"] == "train"] == list(
        range(1, NUM_STEPS + 1))
    assert len(_launches(workdir / "mean_error")) == 1
    assert (workdir / "mean_error" / "stderr.log").read_bytes() == log
    rows = _check_table(workdir, resumed.stdout)["rows"]
    assert [row["metrics"] for row in rows] == [row["metrics"] for row in table["rows"]]

    # Once both are finished, a rerun starts no trainer and writes the same table.
    logs = {run: (workdir / run / "stderr.log").read_bytes() for run in ("mean_error", "box_iou")}
    again = _sweep(sweep_file, workdir, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("finished, skipped") == 2
    for run, log in logs.items():
        assert (workdir / run / "stderr.log").read_bytes() == log
    assert [len(_launches(workdir / run)) for run in ("mean_error", "box_iou")] == [1, 2]
    assert json.loads((workdir / "tiny.json").read_text())["rows"] == rows


def test_a_failing_run_is_reported_and_the_sweep_goes_on(tmp_path):
    (tmp_path / "a_file").write_text("not a folder")
    unwritable = str(tmp_path / "a_file" / "data")  # the trainer fails on it before compiling
    sweep_file = _write_sweep(tmp_path / "broken.py",
                              {"first": {"input.data_dir": unwritable},
                               "second": {"input.data_dir": unwritable}}, tmp_path / "data")
    result = _sweep(sweep_file, tmp_path / "runs", timeout=300)
    assert result.returncode == 1
    assert "2 of 2 runs failed (first, second)" in result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    rows = json.loads((tmp_path / "runs" / "broken.json").read_text())["rows"]
    for row in rows:
        assert row["exit_code"] == 2 and row["metrics"] is None
        assert row["error"].startswith("train: error: ") and "not a directory" in row["error"]
        assert row["status"] == f"failed (exit 2): {row['error']}"
        assert f"- {row['run']}: {row['status']}" in result.stdout


def test_a_misspelt_key_fails_before_anything_trains(tmp_path):
    sweep_file = _write_sweep(tmp_path / "typo.py",
                              {"good": {}, "typo": {"model.atention": "box"}}, tmp_path / "data")
    result = _sweep(sweep_file, tmp_path / "runs", timeout=120)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert "run typo: model.atention is not a setting of tests/configs/tiny_train.py; did you " \
           "mean model.attention?" in result.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("overrides, message", [
    ({"model.ssk": "maybe"}, "--config.model.ssk=maybe: ('Non-boolean argument"),
    ({"model.stage_channels": 8}, "model.stage_channels must be 4 integers (got (8,))"),
    ({"model": {"capacities": {"conv7": 10}}}, "model.capacities.conv7 is not a setting"),
])
def test_overrides_the_config_cannot_take_are_refused(tmp_path, overrides, message):
    sweep_file = _write_sweep(tmp_path / "bad.py", {"bad": overrides}, tmp_path / "data")
    with pytest.raises(SweepFileError, match="run bad: ") as error:
        load_sweep(sweep_file)
    assert message in str(error.value)


def test_a_folder_holding_another_config_is_refused(tmp_path):
    sweep = load_sweep(_write_sweep(tmp_path / "s.py", {"a": {}}, tmp_path / "data"))
    run = sweep.runs[0]
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "config.json").write_text(json.dumps({"train": {"seed": 1}}))
    with pytest.raises(SweepRunError, match="run a: .* holds a run of another config"):
        run_state(tmp_path / "a", run)


def test_the_error_line_is_the_reason_not_a_progress_bar():
    bar = "\rtraining:   0%|          | 0/2 [00:00<?, ?step/s]"
    assert error_line(f"{bar}train: error: no data; make some\n{bar}\n") == (
        "train: error: no data; make some")
    assert error_line("Traceback (most recent call last):\n  File x\nValueError: bad\n" + bar) \
        == "ValueError: bad"
    assert error_line("warning: slow\n" + bar) == "warning: slow"


@pytest.mark.parametrize("name", ["cpu_components", "cpu_bev", "cpu_attention",
                                  "paper_components", "paper_bev", "paper_attention",
                                  "cpu_long_levers"])
def test_the_shipped_sweeps_resolve(name):
    sweep = load_sweep(ROOT / "experiments" / "sweeps" / f"{name}.py")
    names = {run.name for run in sweep.runs}
    assert {"voxelkp"} <= names or {"levers", "no_levers"} <= names
    assert set(sweep.paper) <= names


def test_trainers_share_a_compilation_cache_in_the_sweep_folder(tmp_path):
    env = trainer_env(tmp_path, {"PYTHONPATH": "elsewhere"})
    assert env["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / ".jax_cache")
    assert env["PYTHONPATH"] == os.pathsep.join([str(ROOT), "elsewhere"])
    assert trainer_env(tmp_path, {"JAX_COMPILATION_CACHE_DIR": "/mine"})[
        "JAX_COMPILATION_CACHE_DIR"] == "/mine"


def _metrics(mpjpe_all: float) -> dict:
    """Metrics as eval/scores.json holds them (NaN, nothing to average, as null)."""
    metrics = {name: 0.1 for _, name in METRICS}
    metrics.update({"MPJPE/ALL": mpjpe_all, "MPJPE/HEAD": None})
    return metrics


def test_the_markdown_shows_failures_the_baseline_and_the_paper(tmp_path):
    path = tmp_path / "s.py"
    path.write_text(
        "from experiments.sweep_file import paper_row\n"
        "def get_sweep():\n"
        f"    return dict(base={CONFIG!r}, caption='Two.', runs={{'on': {{}}, "
        "'off': {'model.hybrid': True}}, columns={'model.hybrid': 'hybrid'},\n"
        "                paper={'on': paper_row(mpjpe=(1, 2, 3, 4, 5, 6, 7, 8), pem=0.5)})\n")
    sweep = load_sweep(path)
    keys = switch_keys(sweep)
    assert keys == ["model.hybrid"]
    baseline = {"metrics": _metrics(0.3)}
    outcomes = {
        "on": {"status": "finished", "config": {"a": 1}, "code_versions": ["c" * 40 + "-dirty"],
               "exit_code": None, "error": None,
               "scores": {"model": {"step": 2, "metrics": _metrics(0.25)}, "baseline": baseline}},
        "off": {"status": "failed (exit 2): train: error: no", "scores": None, "config": None,
                "code_versions": [], "exit_code": 2, "error": "train: error: no"},
    }
    rows = [result_row(run, keys, outcomes[run.name]) for run in sweep.runs]
    baselines = baseline_rows(outcomes)
    assert baselines == [{"source": "on", "metrics": _metrics(0.3)}]
    lines = format_markdown(sweep, keys, rows, baselines).splitlines()
    split = lines.index(next(line for line in lines if line.startswith("The paper")))
    lines, paper = lines[:split], lines[split:]
    header = next(line for line in lines if line.startswith("| run "))
    assert [c.strip() for c in header.strip("|").split("|")] == [
        "run", "hybrid", "MPJPE head", "MPJPE shoulders", "MPJPE elbows", "MPJPE wrists",
        "MPJPE hips", "MPJPE knees", "MPJPE ankles", "MPJPE all", "PEM all", "OKS AP all",
        "heading <= 30", "reversed", "step", "config", "seed", "code"]
    def table(lines):
        return {line.split("|")[1].strip(): [c.strip() for c in line.strip("|").split("|")]
                for line in lines if line.startswith("| ")}

    cells = table(lines)
    assert cells["on"] == ["on", "✗", "n/a", *["0.1000"] * 6, "0.2500", *["0.1000"] * 4, "2",
                           config_hash({"a": 1}), "0", "c" * 12 + "-dirty"]
    assert cells["off"][:3] == ["off", "✓", ""] and cells["off"][-2:] == ["0", ""]
    assert cells["mean-pose baseline"][9] == "0.3000"
    assert "- off: failed (exit 2): train: error: no" in lines
    paper_cells = table(paper)
    assert paper_cells["on"] == ["on", "✗", *(f"{v}.0000" for v in range(1, 9)), "0.5000",
                                 *[""] * 3]
    assert "off" not in paper_cells


def test_the_code_version_is_the_commit_and_says_when_tracked_files_differ(tmp_path):
    assert code_version(tmp_path) == package_version() == f"voxelkp-jax {voxelkp_jax.__version__}"

    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "tracked.py").write_text("x = 1\n")
    git("add", "tracked.py")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "one")
    commit = subprocess.run(["git", "-C", str(tmp_path), "rev-parse", "HEAD"], check=True,
                            capture_output=True, text=True).stdout.strip()
    (tmp_path / "untracked.txt").write_text("ignored")
    assert code_version(tmp_path) == commit
    (tmp_path / "tracked.py").write_text("x = 2\n")
    assert code_version(tmp_path) == f"{commit}-dirty"
    (tmp_path / "sub").mkdir()
    assert code_version(tmp_path / "sub") == package_version()  # inside, not the top


def test_a_run_another_sweep_is_training_is_left_to_it(tmp_path):
    sweep = load_sweep(_write_sweep(tmp_path / "s.py", {"a": {}}, tmp_path / "data"))
    workdir = tmp_path / "a"
    workdir.mkdir()
    with (workdir / ".sweep.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        with pytest.raises(SweepRunError, match="run a: another sweep is training it"):
            train(sweep.runs[0], sweep.base, workdir, "v")
    assert not (workdir / "sweep_run.json").exists()
