"""experiments.plot_curve: a PNG from runs' validation records, one-line errors otherwise."""

import json

import pytest

from experiments import plot_curve


def _run(folder, steps, with_baseline=False):
    folder.mkdir()
    lines = [{"step": s, "split": "train", "loss": 1.0} for s in steps]
    lines += [{"step": s, "split": "val", "MPJPE/ALL": 0.3 - 0.01 * i, "HEADING/WITHIN 30": 0.2,
               "HEADING/REVERSED 30": 0.1} for i, s in enumerate(steps)]
    (folder / "metrics.jsonl").write_text("\n".join(json.dumps(line) for line in lines) + "\n")
    if with_baseline:
        (folder / "eval").mkdir()
        (folder / "eval" / "scores.json").write_text(json.dumps(
            {"baseline": {"metrics": {"MPJPE/ALL": 0.14}}}))
    return folder


def test_curves_of_two_runs_become_one_png(tmp_path):
    a = _run(tmp_path / "a", [500, 1000], with_baseline=True)
    b = _run(tmp_path / "b", [1500, 3000])
    assert [r["step"] for r in plot_curve.validations(a)] == [500, 1000]
    assert plot_curve.baseline_mpjpe(a) == 0.14 and plot_curve.baseline_mpjpe(b) is None
    out = tmp_path / "curve.png"
    plot_curve.main(["--workdir", str(a), "--workdir", str(b), "--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_folder_without_validations_is_one_error(tmp_path):
    with pytest.raises(ValueError, match="no metrics log"):
        plot_curve.validations(tmp_path)
    (tmp_path / "metrics.jsonl").write_text(json.dumps({"step": 1, "split": "train"}) + "\n")
    with pytest.raises(ValueError, match="no validation"):
        plot_curve.validations(tmp_path)
    (tmp_path / "metrics.jsonl").write_text("{not json\n")
    with pytest.raises(ValueError, match="line 1"):
        plot_curve.validations(tmp_path)
