"""The released-layout model's variable shapes (traced, nothing computed) and a state dict with
the released checkpoint's keys (tests/fixtures/released_state_dict.json) and random values."""

import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.configs import voxelkp_released
from voxelkp_jax.model import build_model
from voxelkp_jax.sparse import SparseVoxels

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "released_state_dict.json"
SPATIAL_SHAPE = (61, 1504, 1504)  # Waymo (docs/design.md, Voxelization)


def fixture() -> dict:
    return json.loads(FIXTURE.read_text())


def model_shapes(config=None, capacity: int = 64) -> dict:
    """{"params", "batch_stats"} of jax.ShapeDtypeStruct of `config.model` (the released one)."""
    config = config or voxelkp_released.get_config()
    model = build_model(config.model, batch_size=1)
    voxels = SparseVoxels(jnp.zeros((capacity, 5)), jnp.zeros((capacity, 4), jnp.int32),
                          jnp.zeros((capacity,), bool), SPATIAL_SHAPE, 1)
    return jax.eval_shape(functools.partial(model.init, jax.random.key(0)), voxels)


def random_state_dict(seed: int = 0) -> dict[str, np.ndarray]:
    """The fixture's keys with random values: float tensors N(0, 0.05), running variances in
    [0.5, 1.5), integer buffers 0."""
    rng = np.random.default_rng(seed)
    state = {}
    for key, spec in fixture()["state_dict"].items():
        if spec["dtype"] != "float32":
            state[key] = np.zeros(spec["shape"], np.int64)
        elif key.endswith("running_var"):
            state[key] = rng.uniform(0.5, 1.5, spec["shape"]).astype(np.float32)
        else:
            state[key] = (0.05 * rng.standard_normal(spec["shape"])).astype(np.float32)
    return state
