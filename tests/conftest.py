"""Test-wide JAX settings; they must run before any backend starts.

Two CPU devices so multi-device code paths are exercised everywhere; a persistent compilation cache
in the checkout so reruns skip XLA compilation.
"""

import os
from pathlib import Path

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", 2)
CACHE_DIR = Path(__file__).resolve().parents[1] / ".jax_cache"
jax.config.update("jax_compilation_cache_dir", os.environ.get("VOXELKP_JAX_CACHE", str(CACHE_DIR)))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory):
    """One tiny run folder (tests/trained_workdir.py) for every test that needs a trained model;
    no test changes it."""
    from trained_workdir import make_run

    root = tmp_path_factory.mktemp("trained")
    return make_run(root / "run", root / "data")
