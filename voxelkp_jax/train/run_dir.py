"""A run's folder: WORKDIR/config.json holds the resolved config, the single record from which the
run is rebuilt (docs/design.md, Training).

Rerunning a command on the same folder resumes it, so the config it is given must be the stored one:
a different config is refused with the keys that differ.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import ml_collections

from voxelkp_jax.atomic import write_text_atomic

CONFIG_FILE = "config.json"


class RunDirError(ValueError):
    """The run folder cannot be used: not a folder, not writable, or holds another config."""


def config_values(config: ml_collections.ConfigDict) -> dict:
    """The config as plain JSON values (tuples become lists), the form config.json stores."""
    return json.loads(config.to_json(sort_keys=True))


def _flatten(values: dict, prefix: str = "") -> dict:
    flat = {}
    for key, value in values.items():
        if isinstance(value, dict) and value:
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def differing_keys(a: dict, b: dict) -> list[str]:
    """Dotted names of the settings whose values differ or that only one of `a`, `b` has."""
    fa, fb = _flatten(a), _flatten(b)
    return sorted(k for k in fa.keys() | fb.keys() if fa.get(k, KeyError) != fb.get(k, KeyError))


def prepare(workdir: str | os.PathLike, config: ml_collections.ConfigDict) -> Path:
    """Creates `workdir` (or checks the existing one) and stores `config` as config.json; if one is
    already there it must equal `config`. Returns the folder's absolute path."""
    root = Path(workdir).expanduser().resolve()
    if root.exists() and not root.is_dir():
        raise RunDirError(f"--workdir {root} is a file; give a folder (new or of an earlier run)")
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunDirError(f"--workdir {root} cannot be created ({e.strerror}); choose a folder "
                          "you can write to") from e
    if not os.access(root, os.W_OK | os.X_OK):
        raise RunDirError(f"--workdir {root} is not writable; choose a folder you can write to")
    values = config_values(config)
    stored_path = root / CONFIG_FILE
    if stored_path.exists():
        stored = read_config_values(root)
        differing = differing_keys(stored, values)
        if differing:
            shown = ", ".join(f"{k} ({_flatten(stored).get(k, 'absent')!r} stored, "
                              f"{_flatten(values).get(k, 'absent')!r} given)"
                              for k in differing[:8])
            more = f" and {len(differing) - 8} more" if len(differing) > 8 else ""
            raise RunDirError(f"{stored_path} holds a different config: {shown}{more}; resume "
                              "with the stored config or use a new --workdir")
    else:
        write_text_atomic(stored_path, json.dumps(values, indent=1, sort_keys=True) + "\n")
    return root


def read_config_values(workdir: str | os.PathLike) -> dict:
    path = Path(workdir) / CONFIG_FILE
    try:
        values = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise RunDirError(f"{path} does not exist: {workdir} is not a run folder") from e
    except (OSError, json.JSONDecodeError) as e:
        raise RunDirError(f"{path} cannot be read as JSON ({e}); restore it or start a new "
                          "--workdir") from e
    if not isinstance(values, dict):
        raise RunDirError(f"{path} must hold a JSON object, got {type(values).__name__}")
    return values


def load_config(workdir: str | os.PathLike) -> ml_collections.ConfigDict:
    """The run's config from its config.json, locked (a misspelt key raises)."""
    config = ml_collections.ConfigDict(read_config_values(workdir))
    config.lock()
    return config
