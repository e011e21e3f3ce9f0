"""Learning curves of training runs from their validation records, as one PNG.

    python -m experiments.plot_curve --workdir runs/long [--workdir runs/demo ...] \
        --out docs/images/learning_curve.png

Reads each run's `metrics.jsonl` (the validations the trainer logs every `eval.every` steps, split
"val") and draws MPJPE/ALL and the heading shares of the matched humans (within 30 degrees of the
truth, and of its reverse) against the step, one colour per run. A run whose `eval/scores.json`
holds a "baseline" also gets the baseline's MPJPE/ALL and 0.7 times it (the goal) as lines.
"""

from __future__ import annotations

import json
from pathlib import Path

from absl import flags

from experiments import cli, outputs
from voxelkp_jax.atomic import atomic_path

METRICS_FILE = "metrics.jsonl"


def define_flags(flag_values) -> None:
    flags.DEFINE_multi_string("workdir", None, "a training run's folder (repeat for several)",
                              required=True, flag_values=flag_values)
    cli.define(flag_values, "out", cli.output_file, None, "PNG file to write", required=True)
    outputs.define_overwrite_flag(flag_values, "the PNG")


def validations(workdir: Path) -> list[dict]:
    """The validation records of a run, in step order."""
    path = workdir / METRICS_FILE
    if not path.is_file():
        raise ValueError(f"{path}: no metrics log; is {workdir} a training run's folder?")
    records = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        try:
            record = json.loads(line)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}, line {number}: not JSON ({e}); the log is corrupt") from e
        if record.get("split") == "val":
            records.append(record)
    if not records:
        raise ValueError(f"{path} holds no validation; train with eval.every > 0")
    return sorted(records, key=lambda r: r["step"])


def baseline_mpjpe(workdir: Path) -> float | None:
    scores = workdir / "eval" / "scores.json"
    if not scores.is_file():
        return None
    baseline = json.loads(scores.read_text()).get("baseline")
    return None if baseline is None else baseline["metrics"]["MPJPE/ALL"]


def plot(workdirs: list[Path], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    for colour, workdir in zip(plt.rcParams["axes.prop_cycle"].by_key()["color"], workdirs,
                               strict=False):
        records = validations(workdir)
        steps = [r["step"] for r in records]
        left.plot(steps, [r["MPJPE/ALL"] for r in records], "o-", color=colour,
                  label=workdir.name)
        baseline = baseline_mpjpe(workdir)
        if baseline is not None:
            left.axhline(baseline, color=colour, linestyle="--", linewidth=1,
                         label=f"{workdir.name}: true-heading baseline")
            left.axhline(0.7 * baseline, color=colour, linestyle=":", linewidth=1,
                         label="0.7 x baseline (goal)")
        if "HEADING/WITHIN 30" in records[0]:
            right.plot(steps, [r["HEADING/WITHIN 30"] for r in records], "o-", color=colour,
                       label=f"{workdir.name}: within 30 deg")
            right.plot(steps, [r["HEADING/REVERSED 30"] for r in records], "x--", color=colour,
                       label=f"{workdir.name}: reversed within 30 deg")
    right.axhline(1 / 6, color="grey", linewidth=1, label="chance (1/6)")
    left.set(xlabel="step", ylabel="MPJPE/ALL (m)", title="validation MPJPE")
    right.set(xlabel="step", ylabel="share of matched humans", title="box heading",
              ylim=(0, 1))
    for ax in (left, right):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    figure.tight_layout()
    with atomic_path(out) as temporary:
        figure.savefig(temporary, format="png", dpi=110)
    plt.close(figure)


def main(argv=None) -> None:
    args = cli.parse_flags(define_flags, argv, doc=__doc__)
    outputs.check_output_file(args.out, args.overwrite, inputs=args.workdir)
    plot([Path(w) for w in args.workdir], Path(args.out))
    print(args.out)


if __name__ == "__main__":
    cli.run(main)
