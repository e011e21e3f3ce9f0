"""Everything one short GPU session should measure, written to one JSON file.

    pip install -e '.[cuda]'        # the CUDA build of jaxlib (README, "Speed" for the version)
    python -m experiments.bench.gpu [--out bench_gpu.json] [--quick]

In order, each part's results written as soon as it ends (so a session cut short keeps them):
1. `oracle`: subm_conv (3x3x3, 5x5x5, dilated) and sparse_conv (k3 s2, k5 s2) forward and
   gradients on the device against `lax.conv_general_dilated` on the zero-filled dense grid
   (`voxelkp_jax.sparse.testing`), at highest matmul precision so that only the sparse index logic
   is compared; the error at the default precision (TF32 on recent GPUs) is reported beside it.
2. `sparse`: `experiments.bench.sparse` on its two frames at 64 and 128 channels (no scaling
   rows).
3. `model`: `experiments.bench.model` on the paper config at batch 2 (forward, forward+backward,
   peak device memory, useful FLOP).
4. `train_step`: `voxelkp_jax.train.step`'s jit driver on the paper config, 2 procedural frames per
   device: the memory XLA assigns it and its compile, the first step and the median step.
5. `train_settings`: the same for each `TRAIN_SETTINGS` (train.remat x train.compute_dtype), what
   each costs in step time and saves in memory.
Estimated at 10 minutes on one GPU, mostly compiles (not yet run on one); the parts most worth
having come first, so a session cut short loses the least. `--quick` shrinks every part (1,500
voxels, a small model without attention: its forward, and a train step on one frame) to check the
script end to end on a CPU: a few minutes on 2 busy cores, most of it compiling.
"""

from __future__ import annotations

import json
import os
import time

from absl import flags

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # peak memory = what is used

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from experiments import cli, outputs  # noqa: E402
from experiments.bench import (
    model as bench_model,  # noqa: E402
    sparse as bench_sparse,  # noqa: E402
)
from experiments.bench.memory import compiled_memory, peak_memory  # noqa: E402
from experiments.configs import synthetic_demo, voxelkp_waymo  # noqa: E402
from voxelkp_jax import build, sparse  # noqa: E402
from voxelkp_jax.atomic import write_text_atomic  # noqa: E402
from voxelkp_jax.sparse.testing import dense_conv, random_voxels, read_sites  # noqa: E402
from voxelkp_jax.synthetic import generate_frame  # noqa: E402

ORACLE_TOLERANCE = 1e-4  # max |sparse - dense| over max |dense|, f32 at highest precision
# (name, kernel, stride, padding, dilation); stride None is a submanifold conv
ORACLE_CASES = (("subm 3x3x3", 3, None, 1, 1), ("subm 5x5x5", 5, None, 2, 1),
                ("subm 3x3x3 dilation 2", 3, None, 2, 2), ("sparse k3 s2 p1", 3, 2, 1, 1),
                ("sparse k5 s2 p2", 5, 2, 2, 1))


def _oracle_case(x, name, kernel, stride, padding, dilation, channels) -> dict:
    weight = jax.random.normal(jax.random.key(kernel), (kernel,) * 3 + (channels, channels))
    weight = weight / np.sqrt(kernel ** 3 * channels)
    cotangent_key = jax.random.key(7)
    if stride is None:
        conv = lambda f, w: sparse.subm_conv(x.replace(features=f), w, dilation=dilation)
        geometry = dict(stride=(1,) * 3, padding=(padding,) * 3, dilation=(dilation,) * 3)
    else:
        conv = lambda f, w: sparse.sparse_conv(x.replace(features=f), w, stride=stride,
                                               padding=padding, out_capacity=4 * x.capacity)[0]
        geometry = dict(stride=(stride,) * 3, padding=(padding,) * 3, dilation=(1,) * 3)

    def losses(f, w):
        out = conv(f, w)
        cotangent = jax.random.normal(cotangent_key, out.features.shape) * out.mask[:, None]
        dense = read_sites(dense_conv(x, f, w, **geometry), out.coords) * out.mask[:, None]
        return jnp.sum(out.features * cotangent), jnp.sum(dense * cotangent), out.features, dense

    def compared(f, w):
        """Relative errors of the sparse forward, feature and weight gradients (one compile)."""
        _, _, got, want = losses(f, w)
        sparse_grads = jax.grad(lambda f, w: losses(f, w)[0], argnums=(0, 1))(f, w)
        dense_grads = jax.grad(lambda f, w: losses(f, w)[1], argnums=(0, 1))(f, w)
        mask = x.mask[:, None]
        pairs = ((got, want), (sparse_grads[0] * mask, dense_grads[0] * mask),
                 (sparse_grads[1], dense_grads[1]))
        return jnp.stack([jnp.max(jnp.abs(a - b)) / jnp.maximum(jnp.max(jnp.abs(b)), 1e-30)
                          for a, b in pairs])

    def errors():
        return [float(e) for e in jax.jit(compared)(x.features, weight)]

    with jax.default_matmul_precision("highest"):
        forward, d_features, d_weight = errors()
    # XLA:CPU computes f32 products at full precision either way
    default_forward = forward if jax.default_backend() == "cpu" else errors()[0]
    worst = max(forward, d_features, d_weight)
    return dict(case=name, forward_error=forward, feature_grad_error=d_features,
                weight_grad_error=d_weight, worst_error=worst,
                default_precision_forward_error=default_forward, passed=worst <= ORACLE_TOLERANCE)


def oracle_check(quick: bool) -> list[dict]:
    """Every `ORACLE_CASES` conv against the dense oracle on the default device."""
    channels = 4 if quick else 16
    x = random_voxels(0, spatial_shape=(9, 10, 11) if quick else (16, 40, 40), batch_size=2,
                      num_active=60 if quick else 1500, capacity=160 if quick else 3200,
                      channels=channels)
    x = x.replace(features=jnp.where(x.mask[:, None], x.features, 0))
    cases = (ORACLE_CASES[0], ORACLE_CASES[3]) if quick else ORACLE_CASES
    return [_oracle_case(x, *case, channels) for case in cases]


def train_step_timing(config, *, batch_size: int, repeats: int, seed: int) -> dict:
    """The jit training driver on `batch_size` procedural frames per local device: the memory
    XLA assigns the step and its ahead-of-time compile, the first step's seconds and the median
    of `repeats` further steps on that batch."""
    batcher = build.batcher(config)
    frames = batch_size * jax.local_device_count()
    batch = batcher([generate_frame(seed + i) for i in range(frames)], np.random.default_rng(seed))
    driver = build.train_driver(config, kind="jit", batch_size=batch_size)
    state, placed = driver.init_state(batch, jax.random.key(0)), driver.place_batch(batch)
    start = time.perf_counter()
    memory = compiled_memory(driver.compile(state, placed))
    compile_s = time.perf_counter() - start
    runs = []
    for _ in range(1 + repeats):
        start = time.perf_counter()
        state, metrics = driver.step(state, placed)
        jax.block_until_ready(metrics)
        runs.append(time.perf_counter() - start)
    finite = all(bool(np.all(np.isfinite(np.asarray(v)))) for v in jax.tree.leaves(metrics))
    peak_bytes, peak_source = peak_memory()
    return dict(batch_per_device=batch_size, devices=jax.local_device_count(),
                remat=config.train.remat, compute_dtype=config.train.compute_dtype,
                compiled_memory_bytes=memory, compile_s=compile_s, first_step_s=runs[0],
                step_s=float(np.median(runs[1:])), metrics_finite=finite,
                peak_memory_bytes=peak_bytes, peak_memory_source=peak_source)


# (train.remat, train.compute_dtype) of the `train_settings` part, after the default config's
# `train_step`: what each costs in step time and saves in memory on the device
TRAIN_SETTINGS = (("none", "float32"), ("stages", "float32"), ("blocks", "bfloat16"),
                  ("stages", "bfloat16"))


def train_settings_timing(repeats: int, seed: int) -> list[dict]:
    """`train_step_timing` on the paper config at 2 frames a device for each of TRAIN_SETTINGS
    (the process's peak memory is the largest so far, so compare their compiled memory)."""
    rows = []
    for remat, dtype in TRAIN_SETTINGS:
        config = voxelkp_waymo.get_config()
        config.train.remat, config.train.compute_dtype = remat, dtype
        rows.append(train_step_timing(config, batch_size=2, repeats=repeats, seed=seed))
    return rows


def quick_model_config():
    """synthetic_demo with one block per stage and no attention or hybrid branch: few convs, so a
    CPU compiles it in seconds."""
    config = synthetic_demo.get_config()
    config.model.block_layout = "res;res;res;res"
    config.model.attention = "none"
    config.model.hybrid = False
    config.model.stem_blocks = 1
    return config


def run(out_path: str, quick: bool) -> dict:
    result = dict(devices=[str(d) for d in jax.devices()],
                  device_kind=jax.devices()[0].device_kind, jax=jax.__version__, quick=quick)

    def part(name, fn):
        start = time.perf_counter()
        result[name] = fn()
        result[f"{name}_wall_s"] = round(time.perf_counter() - start, 1)
        write_text_atomic(out_path, json.dumps(result, indent=2))
        print(f"{name}: done in {result[f'{name}_wall_s']} s", flush=True)

    part("oracle", lambda: oracle_check(quick))
    if quick:
        part("sparse", lambda: bench_sparse.run(4, 1, quick=True, max_voxels=1500,
                                                frames=("scan",)))
        # forward only: compiling the backward would double the run, and it is bench_model's
        # long-standing path; the useful-FLOP count is what the GPU run adds
        part("model", lambda: bench_model.benchmark(quick_model_config(), batch=1, repeats=1,
                                                    seed=0, backward=False))
        part("train_step", lambda: train_step_timing(quick_model_config(), batch_size=1,
                                                     repeats=1, seed=0))
    else:
        part("sparse", lambda: bench_sparse.run(4, 5, quick=False, scaling=False,
                                                channels=(64, 128)))
        part("model", lambda: bench_model.benchmark(voxelkp_waymo.get_config(), batch=2,
                                                    repeats=3, seed=0, backward=True))
        part("train_step", lambda: train_step_timing(voxelkp_waymo.get_config(), batch_size=2,
                                                     repeats=3, seed=0))
        part("train_settings", lambda: train_settings_timing(repeats=3, seed=0))
    result["oracle_passed"] = all(case["passed"] for case in result["oracle"])
    write_text_atomic(out_path, json.dumps(result, indent=2))
    return result


def define_flags(flag_values) -> None:
    cli.define(flag_values, "out", cli.output_file, "bench_gpu.json", "the JSON file to write")
    flags.DEFINE_boolean("quick", False, "tiny inputs and model: checks the script end to end "
                         "on a CPU", flag_values=flag_values)
    outputs.define_overwrite_flag(flag_values, "the --out file")


def main(argv=None) -> None:
    args = cli.parse_flags(define_flags, argv, doc=__doc__)
    outputs.check_output_file(args.out, args.overwrite)
    result = run(args.out, args.quick)
    print(bench_sparse.format_report(result["sparse"]))
    print(bench_model.format_report(result["model"]))
    train = result["train_step"]
    print(f"train step, {train['batch_per_device']} frames per device: first (with compile) "
          f"{train['first_step_s']:.1f} s, then {train['step_s']:.3f} s")
    print("oracle (worst relative error of forward and gradients): " + ", ".join(
        f"{c['case']} {'ok' if c['passed'] else 'FAILED'} {c['worst_error']:.1e}"
        for c in result["oracle"]))
    if not result["oracle_passed"]:
        cli.fail(f"a conv disagrees with the dense oracle on this device (see {args.out}, "
                 "\"oracle\"); report it with that file")


if __name__ == "__main__":
    cli.run(main)
