"""The ablations' switches build, run, and have gradients for all their parameters; no retracing.

Each case is one whole-model compile (a minute of CPU), so the cases cover every value of every
switch of the paper's ablation table (docs/design.md, Ablations) rather than every row (ten
compiles before, 2026-12-24): the rows between the baseline and the full model (spatial BEV
alone, + SSK, + box attention, the full model without attention) only combine switch values the
cases below run, and `python -m experiments.sweep --sweep=experiments/sweeps/cpu_components.py`
trains each row."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import default
from voxelkp_jax.model.predictions import HEAD_WIDTHS, OPTIONAL_HEAD_WIDTHS
from voxelkp_jax.model.voxelkp import build_model
from voxelkp_jax.sparse import SparseVoxels

# conv2..conv6: 15x32x32, 8x16x16, 4x8x8, 2x4x4, 1x2x2 (head grid 8x8). The z extents halve
# evenly as on Waymo (61, 31, 16, 8, 4, 2), so the naive-3D alignment (2z + 1, 4z + 2) fits.
SHAPE = (29, 64, 64)
CAPACITY = 300

# Overrides of the full model. Together they set every switch to each of its values: SSK,
# attention (none / box / stratified), the hybrid branch and channel compensation on and off, the
# three BEV modes, the optional direction head.
VARIANTS = {
    "voxelnext_baseline": dict(ssk=False, attention="none", hybrid=False, bev="voxelnext"),
    "full": dict(),
    # Staying 3D keeps every conv4..conv6 voxel (and the neck dilates in 3D): larger capacities.
    "naive3d": dict(bev="naive3d", capacities=dict(conv2=350, conv3=250, conv4=100, conv5=50,
                                                   conv6=25, bev=200, neck=400)),
    # Three switches that touch different parts (the stages' attention, the heads, the spatial
    # BEV's width), so one compile serves them (a case of its own for compensation before).
    "stratified_attention_direction_head_no_compensation": dict(
        attention="stratified", stratified_window=(4, 4, 4), direction_classifier=True,
        channel_compensation=False),
}


def tiny_config(**overrides):
    model = default.get_config().model
    model.update(dict(
        stem_channels=4, conv2_channels=8, stem_blocks=1, stage_channels=(8, 8, 8, 8),
        block_layout="ssk;ssk;ssk,attn;ssk,attn", attention_heads=2, box_size=(2, 2, 2),
        compensated_channels=12, neck_channels=12, head_channels=8,
        capacities=dict(conv2=350, conv3=250, conv4=100, conv5=50, conv6=25, bev=50,
                        neck=75)))   # per frame; the tests run two frames
    model.update(overrides)
    return model


def clustered_voxels(seed, per_sample, batch_size=2):
    """Surface-like patches: random walks on the grid, so neighbourhoods and boxes are populated."""
    rng = np.random.default_rng(seed)
    coords = []
    for b in range(batch_size):
        steps = rng.integers(-1, 2, size=(4 * per_sample, 3))
        walk = np.cumsum(steps, axis=0) + np.array(SHAPE) // 2
        walk = np.unique(np.clip(walk, 0, np.array(SHAPE) - 1), axis=0)[:per_sample]
        coords.append(np.column_stack([np.full(len(walk), b), walk]))
    coords = np.concatenate(coords)
    features = rng.normal(size=(len(coords), 5)).astype(np.float32)
    return SparseVoxels.from_coords(coords, features, spatial_shape=SHAPE, batch_size=batch_size,
                                    capacity=CAPACITY)


@pytest.mark.slow
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_variant_runs_with_gradients_for_every_parameter(variant):
    model = build_model(tiny_config(**VARIANTS[variant]), batch_size=2)
    first, second = clustered_voxels(0, 110), clustered_voxels(1, 70)
    # Random parameters instead of compiling `init` a second time (the initialisation has its own
    # test). Batch-norm scales stay near 1 and shifts near 0 as Flax initialises them: a random
    # negative shift with a small scale would switch off the ReLU after the SK squeeze, whose batch
    # norm sees only two samples.
    # The noise is NumPy's: drawing it with jax.random would compile a sampler per parameter shape
    # (30 compiles, most of this test's time before).
    shapes = jax.eval_shape(model.init, jax.random.key(0), first)
    rng = np.random.default_rng(0)

    def random_param(path, leaf):
        noise = rng.normal(size=leaf.shape).astype(leaf.dtype)
        if "BatchNorm" in jax.tree_util.keystr(path):
            return ("scale" in jax.tree_util.keystr(path)) + 0.1 * noise
        return 0.3 * noise

    variables = {
        "params": jax.tree_util.tree_map_with_path(random_param, shapes["params"]),
        "batch_stats": jax.tree_util.tree_map_with_path(
            lambda path, leaf: np.full(leaf.shape, "var" in jax.tree_util.keystr(path),
                                       leaf.dtype),
            shapes["batch_stats"])}
    rows = model.capacities["neck"]
    probes = {name: rng.normal(size=(rows, width)).astype(np.float32)
              for name, width in sorted({**HEAD_WIDTHS, **OPTIONAL_HEAD_WIDTHS}.items())}

    @jax.jit
    @chex.assert_max_traces(n=1)
    def loss_and_grad(params, batch_stats, voxels):
        def loss(params):
            predictions, _ = model.apply({"params": params, "batch_stats": batch_stats}, voxels,
                                         train=True, mutable=["batch_stats"])
            return sum(jnp.sum(head * probes[n]) for n, head in predictions.heads.items()), \
                predictions
        return jax.value_and_grad(loss, has_aux=True)(params)

    chex.clear_trace_counter()
    params, batch_stats = variables["params"], variables["batch_stats"]
    (value, predictions), grads = loss_and_grad(params, batch_stats, first)
    assert np.isfinite(value)
    assert all(int(v) == 0 for v in predictions.overflow.values()), predictions.overflow
    assert int(predictions.mask.sum()) > 0
    widths = {**HEAD_WIDTHS, **({"dir": 2} if VARIANTS[variant].get("direction_classifier")
                                else {})}
    assert set(predictions.heads) == set(widths)
    for name, width in widths.items():
        assert predictions.heads[name].shape == (predictions.mask.shape[0], width)
    zero = [jax.tree_util.keystr(path) for path, g in jax.tree_util.tree_leaves_with_path(grads)
            if not np.any(np.asarray(g) != 0) or not np.all(np.isfinite(np.asarray(g)))]
    assert not zero, f"parameters without a (finite) gradient: {zero}"

    # A batch with fewer valid voxels reuses the compiled step (assert_max_traces would raise).
    (value2, _), _ = loss_and_grad(params, batch_stats, second)
    assert np.isfinite(value2) and value2 != value


def test_heads_start_from_the_released_initialisation():
    model = build_model(tiny_config(), batch_size=2)
    params = jax.jit(model.init)(jax.random.key(0), clustered_voxels(0, 50))["params"]
    heads, names = params["heads"], list(HEAD_WIDTHS)
    assert np.all(np.asarray(heads["hm"]["bias"]) == np.float32(-2.19))
    for name in names[1:]:
        assert np.all(np.asarray(heads[name]["bias"]) == 0)
    # The fused 3x3 conv: head i owns output channels [8 i, 8 (i + 1)); all but the heatmap start
    # Kaiming normal (std sqrt(2 / fan_in), fan_in = 9 * 12 inputs) with zero bias.
    conv, bias = np.asarray(heads["conv"]["kernel"]), np.asarray(heads["conv"]["bias"])
    assert names[0] == "hm" and conv.shape == (3, 3, 12, 8 * len(names))
    np.testing.assert_allclose(conv[..., 8:].std(), np.sqrt(2 / (9 * 12)), rtol=0.1)
    assert np.all(bias == 0)
