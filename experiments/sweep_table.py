"""A sweep's results in the layout of the paper's ablation tables (docs/design.md, Ablations).

One row per run: the switches the runs change against the sweep's base, MPJPE per part group and
over all keypoints, PEM and OKS AP over all keypoints, the shares of matched humans whose heading
lies within 30 degrees of the truth and of its reverse (whether the run learnt which way people
face; docs/results/learning.md), then where the row comes from (the trained
step, the hash of the run's resolved config.json, its seed and the code version that trained it).
The mean-pose baseline of the runs' scores, where present, is a reference row; the paper's numbers
for the same runs follow in a second table of the same layout.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path

from experiments.sweep_file import Run, Sweep, flatten
from experiments.sweep_runs import FINISHED
from voxelkp_jax.atomic import write_text_atomic
from voxelkp_jax.evaluation.scoring import json_safe
from voxelkp_jax.keypoints import PART_GROUPS
from voxelkp_jax.markdown import markdown_table
from voxelkp_jax.train.run_dir import config_values, differing_keys

# (heading, KeypointMetrics.result() name)
METRICS = ([(f"MPJPE {part.lower()}", f"MPJPE/{part}") for part in PART_GROUPS]
           + [("PEM all", "PEM/ALL"), ("OKS AP all", "OKS/ALL AP"),
              ("heading <= 30", "HEADING/WITHIN 30"), ("reversed", "HEADING/REVERSED 30")])
PROVENANCE = ("step", "config", "seed", "code")
BASELINE = "baseline"  # the mean-pose baseline's key in eval/scores.json


def config_hash(values: dict) -> str:
    """The first 12 hex digits of the SHA-256 of a resolved config (sorted-key JSON)."""
    text = json.dumps(values, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def switch_keys(sweep: Sweep) -> list[str]:
    """The settings some run changes against the base: the sweep file's `columns` order first,
    then the rest by name."""
    base = config_values(sweep.base_config)
    changed = set()
    for run in sweep.runs:
        changed.update(differing_keys(base, config_values(run.config)))
    return [k for k in sweep.columns if k in changed] + sorted(changed - set(sweep.columns))


def result_row(run: Run, keys: list[str], outcome: dict) -> dict:
    """The JSON row of one run. `outcome`: "status" (FINISHED or what went wrong), "scores" (its
    eval/scores.json or None), "config" (its config.json values or None), "code_versions" (of
    the launches that trained it), "exit_code" and "error" (the failed launch's last stderr
    line)."""
    settings = flatten(config_values(run.config))
    model = (outcome["scores"] or {}).get("model")
    return {
        "run": run.name, "status": outcome["status"],
        "switches": {key: settings.get(key) for key in keys},
        "metrics": {name: model["metrics"][name] for _, name in METRICS} if model else None,
        "step": model["step"] if model else None,
        "config_hash": config_hash(outcome["config"]) if outcome["config"] else None,
        "seed": run.seed, "code_version": ", ".join(outcome["code_versions"]) or None,
        "exit_code": outcome["exit_code"], "error": outcome["error"],
    }


def baseline_rows(outcomes: dict[str, dict]) -> list[dict]:
    """The mean-pose baseline's metrics from the runs' scores, once per distinct baseline (runs
    on the same data share one): [{"source": first run name, "metrics": {...}}]."""
    rows, seen = [], set()
    for name, outcome in outcomes.items():
        baseline = (outcome["scores"] or {}).get(BASELINE)
        if baseline is None:
            continue
        metrics = {key: baseline["metrics"][key] for _, key in METRICS}
        text = json.dumps(json_safe(metrics), sort_keys=True)
        if text not in seen:
            seen.add(text)
            rows.append({"source": name, "metrics": metrics})
    return rows


def _switch_cell(value) -> str:
    if isinstance(value, bool):
        return "✓" if value else "✗"
    if isinstance(value, list):
        return "(" + ", ".join(map(str, value)) + ")"
    return str(value)


def _metric_cells(metrics: dict | None, missing: str) -> list[str]:
    """Four-decimal cells; `missing` where a value is None or NaN (nothing to average)."""
    def number(value):
        return missing if value is None or math.isnan(value) else f"{value:.4f}"

    return [number(metrics.get(name)) if metrics else "" for _, name in METRICS]


def _short_commits(version: str | None) -> str | None:
    """Commits as their first 12 hex digits (the JSON keeps them whole)."""
    return version and re.sub(r"\b([0-9a-f]{12})[0-9a-f]{28}\b", r"\1", version)


def _table(sweep: Sweep, keys: list[str], rows: list[list], provenance: bool) -> str:
    headings = ["run", *(sweep.columns.get(k, k) for k in keys), *(h for h, _ in METRICS)]
    align = "l" * (1 + len(keys)) + "r" * len(METRICS)
    if provenance:
        headings += PROVENANCE
        align += "rlrl"
    return markdown_table(headings, rows, align=align)


def format_markdown(sweep: Sweep, keys: list[str], rows: list[dict],
                    baselines: list[dict]) -> str:
    """Caption, the results table, one line per run that did not finish, the paper's table."""
    table = [[row["run"], *(_switch_cell(row["switches"][k]) for k in keys),
              *_metric_cells(row["metrics"], "n/a"), row["step"], row["config_hash"], row["seed"],
              _short_commits(row["code_version"])] for row in rows]
    for baseline in baselines:
        source = f" ({baseline['source']})" if len(baselines) > 1 else ""
        table.append([f"mean-pose baseline{source}", *[""] * len(keys),
                      *_metric_cells(baseline["metrics"], "n/a"), *[None] * len(PROVENANCE)])
    common = ", ".join(f"`{k}={v!r}`" for k, v in sweep.overrides.items()) or "none"
    lines = [f"# {sweep.name}", "", sweep.caption, "",
             f"Base config `{sweep.base}`; set for every run: {common}. MPJPE in metres; config: "
             "the hash of the run's resolved config.json.", "",
             _table(sweep, keys, table, provenance=True), ""]
    unfinished = [row for row in rows if row["status"] != FINISHED]
    lines += [f"- {row['run']}: {row['status']}" for row in unfinished] + [""] * bool(unfinished)
    paper = [[row["run"], *(_switch_cell(row["switches"][k]) for k in keys),
              *_metric_cells(sweep.paper[row["run"]], "")]
             for row in rows if row["run"] in sweep.paper]
    if paper:
        lines += ["The paper's numbers for these runs (Waymo v1.4.2 val; blank: not reported):", "",
                  _table(sweep, keys, paper, provenance=False), ""]
    return "\n".join(lines)


def write_tables(folder: Path, sweep: Sweep, keys: list[str], rows: list[dict],
                 baselines: list[dict]) -> Path:
    """DIR/<sweep name>.md and DIR/<sweep name>.json, each written atomically; returns the
    Markdown's path."""
    record = {"sweep": str(sweep.path), "base": sweep.base, "caption": sweep.caption,
              "overrides": sweep.overrides, "switches": keys, "rows": rows,
              "baselines": baselines, "paper": sweep.paper}
    write_text_atomic(folder / f"{sweep.name}.json",
                      json.dumps(json_safe(record), indent=1, allow_nan=False) + "\n")
    path = folder / f"{sweep.name}.md"
    write_text_atomic(path, format_markdown(sweep, keys, rows, baselines))
    return path
