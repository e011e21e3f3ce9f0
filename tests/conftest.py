"""Test-wide JAX settings; they must run before any backend starts.

Two CPU devices so multi-device code paths are exercised everywhere; a persistent compilation cache
in the checkout so reruns skip XLA compilation; and XLA's backend optimisation off, since the tests
spend far more time compiling than running: it halves compile times (the same operations, less
optimised machine code). An XLA_FLAGS of your own replaces that setting; the subprocesses the
tests start inherit it.
"""

import os
from pathlib import Path

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", 2)
CACHE_DIR = Path(__file__).resolve().parents[1] / ".jax_cache"
jax.config.update("jax_compilation_cache_dir", os.environ.get("VOXELKP_JAX_CACHE", str(CACHE_DIR)))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory):
    """One tiny run folder (tests/support/trained_workdir.py) for every test that needs a trained
    model; no test changes it."""
    from support.trained_workdir import make_run

    root = tmp_path_factory.mktemp("trained")
    return make_run(root / "run", root / "data")
