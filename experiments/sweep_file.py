"""A sweep file and its runs, resolved against the base config before anything trains.

A sweep file is Python with `get_sweep()` returning a dict (experiments/sweeps/ holds the paper's
ablation tables):

    base       the config file every run starts from (`--config=` of `experiments.train`)
    caption    what the table shows
    runs       {name: {dotted config key: value}}: one trainer run per name, in table order
    overrides  (optional) {dotted key: value} applied to every run before its own
    columns    (optional) {dotted key: table heading} for the switches the runs change
    paper      (optional) {run name: paper_row(...)}: the paper's numbers for that run

Each run becomes one trainer command line; it is parsed here by the trainer's own flag parser, so
a misspelt key, a value of the wrong type or one the command line cannot carry fails now, with the
run and key named, instead of after other runs have trained.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.util
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import ml_collections

from experiments import run_config
from voxelkp_jax.keypoints import PART_GROUPS
from voxelkp_jax.train.run_dir import config_values

TRAIN_MODULE = "experiments.train"
SEED_KEY = "train.seed"
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
_REQUIRED, _OPTIONAL = {"base", "caption", "runs"}, {"overrides", "columns", "paper"}


class SweepFileError(ValueError):
    """The sweep file cannot be run as written (a user error: reported in one line)."""


@dataclasses.dataclass(frozen=True)
class Run:
    """One trainer run of a sweep.

    overrides: the sweep's and the run's own settings, flattened to dotted keys, seed included.
    config: the base config with them applied, as the trainer will resolve it.
    """

    name: str
    overrides: dict[str, object]
    config: ml_collections.ConfigDict

    @property
    def seed(self) -> int:
        return int(self.config.train.seed)

    def train_args(self, base: str, workdir: Path) -> list[str]:
        """`experiments.train`'s arguments for this run in `workdir`."""
        return [f"--config={base}", *override_args(self.overrides), f"--workdir={workdir}"]


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A loaded sweep file. base_config: the base with the sweep-wide overrides, the reference
    the table's switch columns compare each run with."""

    path: Path
    base: str
    caption: str
    columns: dict[str, str]
    runs: tuple[Run, ...]
    overrides: dict[str, object]
    paper: dict[str, dict[str, float | None]]
    base_config: ml_collections.ConfigDict

    @property
    def name(self) -> str:
        return self.path.stem


def paper_row(mpjpe: Sequence[float], pem: float | None = None,
              oks_ap: float | None = None) -> dict[str, float | None]:
    """A paper table row as metric names of `KeypointMetrics.result()`: `mpjpe` per part group
    in PART_GROUPS' order (head, shoulders, elbows, wrists, hips, knees, ankles, all); PEM and
    OKS AP over all keypoints where the paper gives them."""
    if len(mpjpe) != len(PART_GROUPS):
        raise SweepFileError(f"paper_row needs {len(PART_GROUPS)} MPJPE values "
                             f"({', '.join(PART_GROUPS)}), got {len(mpjpe)}")
    row = {f"MPJPE/{part}": float(v) for part, v in zip(PART_GROUPS, mpjpe, strict=True)}
    row.update({"PEM/ALL": pem, "OKS/ALL AP": oks_ap})
    return row


def _flag_text(value) -> str:
    """How the trainer's command line spells `value` (its flag parser reads it back)."""
    if isinstance(value, str):
        return value
    if isinstance(value, list):
        value = tuple(value)
    return repr(value)


def override_args(overrides: dict[str, object]) -> list[str]:
    """The trainer's `--config.KEY=VALUE` arguments for `overrides`."""
    return [f"--config.{key}={_flag_text(value)}" for key, value in overrides.items()]


def flatten(values: Mapping, prefix: str = "") -> dict[str, object]:
    """Nested settings as {dotted key: value}."""
    flat = {}
    for key, value in values.items():
        if isinstance(value, Mapping):
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _plain(value):
    """`value` as config.json stores it (tuples as lists), for comparing."""
    return json.loads(json.dumps(value))


def _load_module(path: Path):
    spec = importlib.util.spec_from_file_location(f"sweep_{path.stem}", path)
    if spec is None:
        raise SweepFileError(f"sweep file {path} must be a Python file (.py)")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except FileNotFoundError as e:
        raise SweepFileError(f"sweep file {path} does not exist; give a file like "
                             "experiments/sweeps/cpu_components.py") from e
    if not callable(getattr(module, "get_sweep", None)):
        raise SweepFileError(f"sweep file {path} has no get_sweep() function")
    return module


def _check_layout(path: Path, sweep) -> None:
    if not isinstance(sweep, dict):
        raise SweepFileError(f"{path}: get_sweep() must return a dict, got {type(sweep).__name__}")
    missing, unknown = _REQUIRED - sweep.keys(), sweep.keys() - _REQUIRED - _OPTIONAL
    if missing or unknown:
        raise SweepFileError(f"{path}: get_sweep() lacks {sorted(missing)} / has unknown "
                             f"{sorted(unknown)}; it takes {sorted(_REQUIRED | _OPTIONAL)}")
    runs = sweep["runs"]
    if not isinstance(runs, dict) or not runs:
        raise SweepFileError(f"{path}: runs must be a non-empty dict {{name: overrides}}")
    for name, overrides in runs.items():
        if not isinstance(name, str) or not _NAME.fullmatch(name):
            raise SweepFileError(f"{path}: run name {name!r} must be letters, digits, '_', '.' or "
                                 "'-' (it names the run's folder)")
        if not isinstance(overrides, dict):
            raise SweepFileError(f"{path}: run {name}'s overrides must be a dict, got "
                                 f"{type(overrides).__name__}")
    stray = set(sweep.get("paper", {})) - set(runs)
    if stray:
        raise SweepFileError(f"{path}: paper numbers for {sorted(stray)}, which are not runs")


def _parse_trainer_config(base: str, overrides: dict[str, object]) -> ml_collections.ConfigDict:
    """The config `experiments.train` builds from these flags, by the same flag definition
    (experiments/run_config.py); ValueError if the flags do not parse."""
    return run_config.load_config(base, override_args(overrides), prog=TRAIN_MODULE)


def _check_keys(where: str, overrides: dict[str, object], known: set[str], base: str) -> None:
    for key in overrides:
        if key not in known:
            close = difflib.get_close_matches(key, sorted(known), n=1)
            hint = f"; did you mean {close[0]}?" if close else ""
            raise SweepFileError(f"{where}: {key} is not a setting of {base}{hint}")


def _resolve(where: str, base: str, overrides: dict[str, object]) -> ml_collections.ConfigDict:
    try:
        config = _parse_trainer_config(base, overrides)
    except ValueError as e:
        raise SweepFileError(f"{where}: {e}") from e
    for key, value in overrides.items():
        parsed = config
        for part in key.split("."):
            parsed = parsed[part]
        if _plain(parsed) != _plain(value):
            raise SweepFileError(f"{where}: {key}={value!r} does not fit the config, whose "
                                 f"command line reads it as {parsed!r}; give a value of the "
                                 "setting's type")
    return config


def load_sweep(path: str | Path) -> Sweep:
    """Loads a sweep file and resolves every run's config (nothing trains).

    Raises SweepFileError naming the file, run and key when a run cannot be built."""
    path = Path(path)
    sweep = _load_module(path).get_sweep()
    _check_layout(path, sweep)
    base = sweep["base"]
    if not Path(base).is_file():
        raise SweepFileError(f"{path}: base config {base} does not exist (paths are relative to "
                             "the folder the sweep runs in)")
    common = flatten(sweep.get("overrides", {}))
    base_values = flatten(config_values(_parse_trainer_config(base, {})))
    _check_keys(f"{path}, overrides", common, set(base_values), base)
    base_config = _resolve(f"{path}, overrides", base, common)
    runs = []
    for name, own in sweep["runs"].items():
        where = f"{path}, run {name}"
        own = flatten(own)
        _check_keys(where, own, set(base_values), base)
        seed = own.get(SEED_KEY, common.get(SEED_KEY, base_values[SEED_KEY]))
        # The seed always goes on the command line, so the run's record shows it.
        overrides = {**common, **own, SEED_KEY: seed}
        runs.append(Run(name, overrides, _resolve(where, base, overrides)))
    columns = sweep.get("columns", {})
    _check_keys(f"{path}, columns", columns, set(base_values), base)
    return Sweep(path=path, base=base, caption=sweep["caption"], columns=dict(columns),
                 runs=tuple(runs), overrides=common, paper=dict(sweep.get("paper", {})),
                 base_config=base_config)

