"""How every command takes the run config: `--config=FILE` and `--config.SECTION.KEY=VALUE`.

FILE is a config module, `experiments/configs/NAME.py` (its `get_config()`, optionally `NAME.py:ARG`
for `get_config(ARG)`), or a run's `WORKDIR/config.json`: its values poured into the base config
(`experiments/configs/default.py`), so each setting keeps its type and overrides parse as for a
config module; the file must hold every setting (a run is rebuilt from it alone, so a missing one is
an error, not a default). The config is locked either way: an unknown key is an error, not a new
setting. Every config is then checked whole (`experiments.config_checks`), so a value out of range
is refused before the command does anything. A trained run's commands (eval, predict, export, probe)
take its config.json this way too (`trained_config`), but only overrides of settings that leave the
trained network as it is (`CHANGEABLE`): scoring (`eval`), decoding (`decode`), the data (`input`)
and the capacities (`model.capacities`, `data.max_voxels`). Commands define the flag through
`cli.parse_flags(..., config=...)`, which calls `define_config_flag` and `check_config_flag`.
"""

from __future__ import annotations

import difflib
import importlib.util
import json
import os
import re
import sys
from collections.abc import Sequence
from pathlib import Path

import ml_collections
from absl import flags
from ml_collections import config_flags

from experiments import config_checks
from experiments.configs import default
from voxelkp_jax.train import run_dir

CONFIGS = Path(__file__).resolve().parent / "configs"
DEFAULT_CONFIG = CONFIGS / "default.py"
HELP = ("the run config: experiments/configs/NAME.py (its get_config()) or a run's "
        "WORKDIR/config.json; change one setting with --config.SECTION.KEY=VALUE")
OVERRIDE = re.compile(r"^--?(no)?config\.")
REQUIRED = "required"  # `cli.parse_flags(config=REQUIRED)`: --config has no default
CHANGEABLE = ("eval.", "decode.", "input.", "model.capacities.", "data.max_voxels")


class ConfigFileError(ValueError):
    """A bad config.json or an unknown `--config.KEY`: the message names the file or the key
    itself (absl's `flag --config=FILE: ` prefix is left off)."""


def _unknown_keys(config: ml_collections.ConfigDict, values: dict, prefix: str = "") -> list[str]:
    unknown = []
    for key, value in values.items():
        if key not in config:
            unknown.append(f"{prefix}{key}")
        elif isinstance(value, dict) and isinstance(config[key], ml_collections.ConfigDict):
            unknown += _unknown_keys(config[key], value, f"{prefix}{key}.")
    return unknown


def _missing_keys(config: ml_collections.ConfigDict, values: dict, prefix: str = "") -> list[str]:
    missing = []
    for key, value in config.items():
        if key not in values:
            missing.append(f"{prefix}{key}")
        elif isinstance(value, ml_collections.ConfigDict) and isinstance(values[key], dict):
            missing += _missing_keys(value, values[key], f"{prefix}{key}.")
    return missing


def from_json(path: str | os.PathLike) -> ml_collections.ConfigDict:
    """The locked config whose resolved values `path` (a run's config.json) holds."""
    try:
        values = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ConfigFileError(f"{path} is not JSON ({e}); give a run's config.json") from None
    if not isinstance(values, dict):
        raise ConfigFileError(f"{path} holds a JSON {type(values).__name__}, not a run's "
                              "config object")
    values = run_dir.with_settings_added(values)
    config = default.get_config()
    unknown = _unknown_keys(config, values)
    if unknown:
        raise ConfigFileError(f"{path}: {', '.join(unknown[:5])} are not settings of this "
                              "version's config; remove them from the file")
    try:
        config.update(values)
    except (TypeError, ValueError) as e:
        raise ConfigFileError(f"{path}: a value has the wrong type ({e})") from None
    missing = _missing_keys(config, values)
    if missing:
        more = f" and {len(missing) - 8} more" if len(missing) > 8 else ""
        raise ConfigFileError(f"{path} lacks the settings {', '.join(missing[:8])}{more}; a run "
                              "is rebuilt from its config.json alone, so add them with the "
                              "values the run used (experiments/configs/default.py has the "
                              "defaults)")
    return config


def from_module(path: str) -> ml_collections.ConfigDict:
    """The locked `get_config()` (or `get_config(ARG)` for `FILE.py:ARG`) of a config module."""
    file, _, argument = path.partition(":")
    spec = importlib.util.spec_from_file_location(f"run_config_{Path(file).stem}", file)
    if spec is None:
        raise ValueError(f"{file} is not a Python module; give experiments/configs/NAME.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ValueError(f"{file} has no get_config(); give experiments/configs/NAME.py")
    config = module.get_config(*([argument] if argument else []))
    if not isinstance(config, ml_collections.ConfigDict):
        raise ValueError(f"{file}: get_config() returned a {type(config).__name__}, not a "
                         "ConfigDict")
    config.lock()
    return config


def unknown_setting(config: ml_collections.ConfigDict, overrides: Sequence[str]) -> str | None:
    """What is wrong with the first `--config.KEY=VALUE` of `overrides` whose KEY `config` lacks
    (with the nearest setting's name where one is close), or None if all exist."""
    for override in overrides:
        key = OVERRIDE.sub("", override).split("=", 1)[0]
        section, parts = config, key.split(".")
        for depth, part in enumerate(parts):
            if not isinstance(section, ml_collections.ConfigDict) or part not in section:
                known = [str(k) for k in section.keys()] if isinstance(
                    section, ml_collections.ConfigDict) else []
                close = difflib.get_close_matches(part, known, n=1)
                at = ".".join(parts[:depth] + close)
                hint = (f"did you mean config.{at}?" if close else
                        f"see {os.path.relpath(DEFAULT_CONFIG)} for the settings")
                return f"unknown setting config.{key}; {hint}"
            section = section[part]
    return None


class RunConfigParser(flags.ArgumentParser):
    """The `--config` flag's parser: a config module or a run's config.json. `sys_argv`: the
    command line its overrides come from (None: this process's), checked here for unknown
    settings so the error names the whole key."""

    def __init__(self, sys_argv: Sequence[str] | None = None):
        self.sys_argv = sys_argv

    def flag_type(self) -> str:
        return "config object"

    def parse(self, argument):
        if isinstance(argument, ml_collections.ConfigDict):
            return argument
        file = str(argument).partition(":")[0]
        if not Path(file).is_file():
            raise ValueError("no such file; give experiments/configs/NAME.py or a run's "
                             "WORKDIR/config.json")
        config = from_json(file) if file.endswith(".json") else from_module(str(argument))
        argv = sys.argv if self.sys_argv is None else self.sys_argv
        unknown = unknown_setting(config, split_overrides(argv[1:])[0])
        if unknown:
            raise ConfigFileError(unknown)
        return config


def define_config_flag(default_path: str | os.PathLike | None, flag_values: flags.FlagValues,
                       sys_argv: Sequence[str] | None = None) -> flags.FlagHolder:
    """Defines `--config` (and its `--config.KEY=VALUE` overrides) on `flag_values`, taking a
    config module or a run's config.json, locked."""
    holder = config_flags.DEFINE_config_file(
        "config", None, HELP, flag_values=flag_values, lock_config=True,
        sys_argv=None if sys_argv is None else list(sys_argv))
    flag_values["config"].parser = RunConfigParser(sys_argv)
    if default_path is not None:
        flag_values.set_default("config", str(default_path))
    return holder


def flag_error_text(error: Exception) -> str:
    """The message of an absl or ml_collections flag error, without the wrappers around it."""
    # ml_collections reports an unknown --config.KEY as an AttributeError around a KeyError whose
    # text is the message.
    while error.args and isinstance(error.args[0], BaseException):
        error = error.args[0]
    if isinstance(error.__cause__ or error.__context__, ConfigFileError):
        return str(error.__cause__ or error.__context__)
    text = str(error.args[0]) if isinstance(error, KeyError) and error.args else str(error)
    return " ".join(text.split())


FLAG_ERRORS = (flags.Error, AttributeError, KeyError, TypeError, ValueError)


def load_config(path: str | os.PathLike, overrides: Sequence[str] = (),
                prog: str = "command") -> ml_collections.ConfigDict:
    """The locked config of `--config=path` with `overrides` (`--config.KEY=VALUE` arguments)
    applied as the absl commands apply them."""
    argv = [prog, f"--config={path}", *overrides]
    flag_values = flags.FlagValues()
    holder = define_config_flag(None, flag_values, argv)
    try:
        flag_values(argv)
    except FLAG_ERRORS as e:
        raise ValueError(flag_error_text(e)) from None
    return config_checks.check(holder.value)


def check_config_flag(flag_values: flags.FlagValues) -> None:
    """After a command parsed its flags: `config_checks.check` of its `--config` (a
    ConfigError naming every setting out of range)."""
    if "config" in flag_values and isinstance(flag_values["config"].parser, RunConfigParser):
        config_checks.check(flag_values["config"].value)


def split_overrides(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """(the `--config.KEY=VALUE` arguments, the others) of a command line."""
    overrides = [a for a in argv if OVERRIDE.match(a)]
    return overrides, [a for a in argv if not OVERRIDE.match(a)]


def split_argv(argv: Sequence[str] | None) -> tuple[list[str], list[str]]:
    """(the `--config.KEY=VALUE` overrides, the other arguments) of a command line (default:
    this process's)."""
    return split_overrides(sys.argv[1:] if argv is None else argv)


def trained_config(workdir: str | os.PathLike,
                   overrides: Sequence[str] = ()) -> ml_collections.ConfigDict:
    """The config of the run in `workdir`: its config.json with `overrides` (`CHANGEABLE`
    settings only) applied, checked whole as `load_config` checks it; a folder without a run is
    named as such."""
    for override in overrides:
        key = OVERRIDE.sub("", override).split("=", 1)[0]
        if not key.startswith(CHANGEABLE):
            raise ValueError(f"{override.split('=', 1)[0]} would change the trained network; "
                             f"after training only {', '.join(k.rstrip('.') for k in CHANGEABLE)}"
                             " settings may change")
    run_dir.read_config_values(workdir)  # a folder without a run is named as such
    return load_config(Path(workdir) / run_dir.CONFIG_FILE, overrides)
