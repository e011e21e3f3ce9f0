"""Turns the authors' released checkpoint into a run folder that eval, predict and export use like
any trained run (docs/using.md, "The authors' checkpoint").

    pip install -e '.[torch]'        # reads the .pth file; nothing else needs torch
    python -m experiments.import_released --checkpoint voxelkp_checkpoint.pth \
        --workdir runs/released [--config.input.data_dir=data/waymo ...]

DIR (new or empty) receives config.json (experiments/configs/voxelkp_released.py, the release's
model settings, with the given `--config.KEY=VALUE` overrides) and checkpoints/0/ holding the
converted variables (voxelkp_jax.model.released_weights) as the trainer writes them. The file is
read with `torch.load(weights_only=True)`: tensors only, no code from the file runs. Training
does not resume from DIR (it holds no optimizer state); start a run with its config instead.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from absl import flags

from experiments import cli
from voxelkp_jax import build, trained
from voxelkp_jax.model import released_weights
from voxelkp_jax.train import run_dir
from voxelkp_jax.train.checkpoint import Checkpoints

CONFIG = Path(__file__).parent / "configs" / "voxelkp_released.py"
STEP = 0  # the converted weights' checkpoint step; no step of this project trained them


def read_state_dict(path: str) -> dict[str, np.ndarray]:
    """{key: array} of an OpenPCDet checkpoint's "model_state" (or of a bare state dict)."""
    try:
        import torch
    except ImportError:
        raise ValueError("reading a .pth checkpoint needs torch: pip install -e '.[torch]'"
                         ) from None
    try:
        loaded = torch.load(path, weights_only=True, map_location="cpu")
    except (OSError, MemoryError):
        raise
    except Exception as e:  # noqa: BLE001 - pickle, zipfile and torch raise many kinds
        raise ValueError(f"{path} is not a PyTorch checkpoint of tensors ({type(e).__name__}); "
                         "give the released voxelkp_checkpoint.pth") from e
    state = loaded.get("model_state", loaded) if isinstance(loaded, dict) else None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor)
                                              for v in state.values()):
        raise ValueError(f"{path} holds no state dict (a model_state of tensors); give the "
                         "released voxelkp_checkpoint.pth")
    return {key: value.detach().cpu().numpy() for key, value in state.items()}


def empty_workdir(text: str) -> Path:
    """--workdir: a new or empty folder, so no run of the user's is ever replaced."""
    path = Path(cli.output_folder(text))
    if path.exists() and any(path.iterdir()):
        raise cli.FlagValueError(f"{text} is not empty; give a new or empty folder")
    return path


def import_released(checkpoint: str, workdir: Path, config) -> dict[str, Any]:
    """Converts `checkpoint` into a run folder at `workdir` for `config`; returns the
    variables."""
    variables = released_weights.convert(read_state_dict(checkpoint),
                                         trained.model_variables(build.predictor(config)))
    root = run_dir.check(workdir, config)
    with Checkpoints(root, asynchronous=False) as checkpoints:
        checkpoints.save(STEP, variables, {})
    run_dir.store_config(root, config)  # last: a folder with a config holds a usable checkpoint
    return variables


def define_flags(flag_values) -> None:
    flags.DEFINE_string("checkpoint", None, "the released .pth file", required=True,
                        flag_values=flag_values)
    cli.define(flag_values, "workdir", empty_workdir, None,
               "the run folder to write (new or empty)", required=True)


def main(argv=None) -> None:
    args = cli.parse_flags(define_flags, argv, doc=__doc__, config=CONFIG)
    import_released(args.checkpoint, args.workdir, args.config)
    print(f"{args.workdir}: the released model as a run (checkpoint {STEP}); score it with "
          f"python -m experiments.eval --workdir={args.workdir}")


if __name__ == "__main__":
    cli.run(main)
