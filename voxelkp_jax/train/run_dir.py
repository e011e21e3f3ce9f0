"""A run's folder: WORKDIR/config.json holds the resolved config, the single record from which the
run is rebuilt (docs/design.md, Training).

Rerunning a command on the same folder resumes it, so the config it is given must be the stored one:
a different config is refused with the keys that differ. One trainer at a time holds
WORKDIR/.train.lock (`trainer_lock`); readers (eval, predict, export) take no lock and may run
beside it.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path

import ml_collections

from voxelkp_jax.atomic import write_text_atomic

CONFIG_FILE = "config.json"
TRAINER_LOCK = ".train.lock"

# Settings added after run folders were first written, each with the value that reproduces how a
# run written before it behaved (the code then had no such choice). A config.json that lacks them
# is read with these values, so older runs still evaluate, predict and resume; a missing setting
# not listed here is still an error. Every setting added to experiments/configs/default.py from
# now on goes here too (tests/experiments/test_run_config.py fails until it does), with the
# value that reproduces the older runs, which is not always its new default.
SETTINGS_ADDED: dict[str, object] = {
    "data.point_features": "absolute",            # 1bcf71d; before it, absolute x, y
    "model.direction_classifier": False,          # 044501c
    "loss.direction_weight": 0.2,                 # 044501c; read only with the classifier
    "loss.dense_regression": False,               # 92efb1f
    "model.block_conv_bias": False,               # a307d91: the released layout's options
    "model.hybrid_bias": False,
    "model.plain_bn_momentum": 0.99,              # the backbone's BN settings, as before
    "model.plain_bn_epsilon": 1e-3,
    "train.remat": "none",                        # issue 25's settings: keep every
    "train.compute_dtype": "float32",             # activation, compute in float32
    "decode.peak_cell": 0.2,                      # 6467e23: read only with decode.peak_filter
    "decode.peak_kernel": 3,
    "model.squeeze_norm": "batch",                # the SSK squeeze's batch norm, as released
    "loss.gaussian_centre": "centre_and_positive",  # the heatmap's two Gaussians, as before
    "model.part_stage": "",                       # no part classifier, as before
    "loss.part_weight": 0.0,
    "model.keypoint_frame": "vehicle",            # keypoints regressed in the vehicle frame
    "loss.part_radius": 0.5,
    "model.ssk_large_kernel": 5,                  # the SK conv's 5x5x5 branch, as released
    "model.ssk_large_dilation": 1,
}


class RunDirError(ValueError):
    """The run folder cannot be used: not a folder, not writable, holds another config, or another
    process holds its lock."""


@contextlib.contextmanager
def exclusive_lock(path: str | os.PathLike, refusal: str,
                   error: type[Exception] = RunDirError) -> Iterator[None]:
    """Holds an exclusive lock on the file `path` (created if missing) for the block; the operating
    system drops it when the process dies, so a killed holder never blocks a rerun. The holder's
    pid, host and start time are written into the file; if another process holds the lock,
    raises `error` `"{refusal} (held by pid P on HOST since TIME)"` at once instead of
    waiting."""
    # "a+": opening must not erase the holder's line before the lock says whose file it is.
    with open(path, "a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            holder = lock.read().strip() or "by a process that is just starting"
            raise error(f"{refusal} (held {holder})") from None
        lock.seek(0)
        lock.truncate()
        started = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
        lock.write(f"by pid {os.getpid()} on {socket.gethostname()} since {started}\n")
        lock.flush()
        yield


def trainer_lock(root: Path) -> contextlib.AbstractContextManager[None]:
    """`exclusive_lock` on ROOT/.train.lock: one trainer per run folder."""
    return exclusive_lock(root / TRAINER_LOCK,
                          f"{root} is being trained by another process; wait for it to finish "
                          "(eval and predict may run meanwhile) or give another --workdir")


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
    """`check` and `store_config`: for callers with nothing to do in between."""
    root = check(workdir, config)
    store_config(root, config)
    return root


def check(workdir: str | os.PathLike, config: ml_collections.ConfigDict) -> Path:
    """Creates `workdir` (or checks the existing one); a config.json already there must equal
    `config`. Writes no file. Returns the folder's absolute path."""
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
    if (root / CONFIG_FILE).exists():
        _check_stored(root, config_values(config))
    return root


def _check_stored(root: Path, values: dict) -> None:
    stored, values = (with_settings_added(v) for v in (read_config_values(root), values))
    differing = differing_keys(stored, values)
    if differing:
        shown = ", ".join(f"{k} ({_flatten(stored).get(k, 'absent')!r} stored, "
                          f"{_flatten(values).get(k, 'absent')!r} given)" for k in differing[:8])
        more = f" and {len(differing) - 8} more" if len(differing) > 8 else ""
        raise RunDirError(f"{root / CONFIG_FILE} holds a different config: {shown}{more}; resume "
                          "with the stored config or use a new --workdir")


def store_config(root: Path, config: ml_collections.ConfigDict) -> None:
    """Writes `config` as ROOT/config.json, or checks the one there (a trainer that held the lock
    meanwhile may have written it) as `check` does."""
    values = config_values(config)
    if (root / CONFIG_FILE).exists():
        _check_stored(root, values)
    else:
        write_text_atomic(root / CONFIG_FILE, json.dumps(values, indent=1, sort_keys=True) + "\n")


def with_settings_added(values: dict) -> dict:
    """`values` (a config.json's) with every SETTINGS_ADDED setting it lacks filled in; the
    sections it names must exist (a file without them is not a run's config)."""
    filled = json.loads(json.dumps(values))
    for key, value in SETTINGS_ADDED.items():
        *sections, name = key.split(".")
        section = filled
        for part in sections:
            section = section.get(part) if isinstance(section, dict) else None
        if isinstance(section, dict):
            section.setdefault(name, value)
    return filled


def read_config_values(workdir: str | os.PathLike) -> dict:
    """A run's config.json as JSON values, as stored (`with_settings_added` adds the settings
    added since it was written)."""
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
    """The run's config from its config.json, with the settings added since it was written
    (`with_settings_added`), locked (a misspelt key raises)."""
    config = ml_collections.ConfigDict(with_settings_added(read_config_values(workdir)))
    config.lock()
    return config
