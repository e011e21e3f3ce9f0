"""Numerical parity with the reference frameworks for the parts of the released model they run on
CPU: the sparse convs with the released kernels, strides and padding against spconv 2.x's CPU
forward, the 2D neck and heads against torch modules declared as the authors' (shijianjian/VoxelKP
at 31309b1: the backbone's conv_out and shared_conv, voxelnext_head.py's SeparateHead), and batch
norm against torch.nn.BatchNorm1d. The weights go through `released_weights` as a checkpoint's do.

Optional: needs the `parity` extra (`pip install -e '.[test,parity]'`; docs/testing.md).

Tolerance: 1e-4 max abs error in float32, with inputs, weights and batch statistics scaled so
every compared output is O(1). Both sides sum the same products (fan-in up to 9 x 384 = 3456) in
different orders, which leaves errors of order 1e-6 (the measured errors are 1e-7 to 1e-6); a
wrong kernel-axis order, a flipped kernel, a transposed 1x1 weight or a wrong eps is O(0.1) or
more.
"""

from __future__ import annotations

import functools

import flax.linen as fnn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import voxelkp_released
from voxelkp_jax import sparse
from voxelkp_jax.model import released_weights
from voxelkp_jax.model.heads import Heads
from voxelkp_jax.model.neck import Neck
from voxelkp_jax.model.predictions import HEAD_WIDTHS
from voxelkp_jax.nn.norm import MaskedBatchNorm, norm_by_name
from voxelkp_jax.sparse.testing import random_voxels

torch = pytest.importorskip("torch")
spconv = pytest.importorskip("spconv.pytorch")
# spconv's CPU kernels race when OpenMP runs them on several threads: with 2 threads, 1 to 3 of
# the eight heads came out up to 0.2 off on each run (never the same ones); with one, all agree to
# 1e-6 on every run.
torch.set_num_threads(1)
nn = torch.nn

TOLERANCE = 1e-4
WIDTH = 384                     # the release's OUT_CHANNEL = SHARED_CONV_CHANNEL
MODEL = voxelkp_released.get_config().model


def max_error(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def valid_rows(x: sparse.SparseVoxels) -> tuple[np.ndarray, np.ndarray]:
    mask = np.asarray(x.mask)
    return np.asarray(x.coords)[mask], np.asarray(x.features)[mask]


def spconv_tensor(x: sparse.SparseVoxels):
    coords, features = valid_rows(x)
    return spconv.SparseConvTensor(torch.from_numpy(features), torch.from_numpy(coords),
                                   list(x.spatial_shape), x.batch_size)


def by_site(coords, features) -> tuple[np.ndarray, np.ndarray]:
    """Rows sorted by (b, z, y, x): both frameworks' outputs in one order."""
    coords, features = np.asarray(coords), np.asarray(features)
    order = np.lexsort(coords.T[::-1])
    return coords[order], features[order]


def assert_same_sites(ours: sparse.SparseVoxels, theirs, tolerance=TOLERANCE) -> float:
    """Same active sites and, per site, features within `tolerance`; returns the max error."""
    our_coords, our_features = by_site(*valid_rows(ours))
    their_coords, their_features = by_site(theirs.indices.numpy(),
                                           theirs.features.detach().numpy())
    np.testing.assert_array_equal(our_coords, their_coords)
    error = max_error(our_features, their_features)
    print(f"max abs error {error:.1e} over {our_features.shape} (max |value| "
          f"{np.abs(their_features).max():.2f})")          # shown by pytest -rP
    assert error < tolerance, error
    return error


def randomize(module: nn.Module, seed: int) -> nn.Module:
    """Random weights with outputs O(1): weights N(0, 1 / fan_in), biases N(0, 0.1); batch norms
    with scale U(0.5, 1.5), bias N(0, 0.1), running mean N(0, 0.1), running var U(0.5, 1.5)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, tensor in module.state_dict().items():
            if not tensor.is_floating_point():
                continue
            shape = tensor.shape
            if name.endswith("running_var") or (name.endswith("weight") and len(shape) == 1):
                value = 0.5 + torch.rand(shape, generator=generator)
            elif name.endswith("weight"):
                fan_in = shape[1:].numel()    # Linear [out, in], spconv [out, *kernel, in]
                value = torch.randn(shape, generator=generator) / fan_in ** 0.5
            else:
                value = 0.1 * torch.randn(shape, generator=generator)
            tensor.copy_(value)
    module.eval()
    # spconv's CPU kernels cannot fuse a bias, which its convs do outside training mode ("cpu
    # don't support act and bias"); in training mode they add it after the conv, the same sum.
    # Its convs have no other training-mode behaviour; the batch norms stay in eval mode.
    for child in module.modules():
        if isinstance(child, spconv.conv.SparseConvolution):
            child.train()
    return module


# --- b. Sparse convs: released kernels, strides and padding against spconv's CPU forward --------

GRID_3D = (8, 13, 11)   # (z, y, x), unequal so that a swapped axis cannot pass; z = conv4's depth
GRID_2D = (13, 11)      # (y, x)
C_IN, C_OUT = 6, 10     # unequal so that a transposed weight cannot pass


def voxels(grid, seed, channels=C_IN, num_active=60):
    return random_voxels(seed, spatial_shape=grid, batch_size=2, num_active=num_active,
                         capacity=2 * num_active + 17, channels=channels)


def spconv_module(cls, kernel, seed, **kwargs):
    return randomize(cls(C_IN, C_OUT, kernel, **kwargs), seed)


def weight(module) -> np.ndarray:
    return module.weight.detach().numpy()


def bias(module):
    return None if module.bias is None else jnp.asarray(module.bias.detach().numpy())


# (where in the release, spconv class, kernel, padding, bias): every SubM of the release.
SUBM = [
    ("conv_input, SparseBasicBlock, SK 3x3x3 branch", spconv.SubMConv3d, 3, 1, True),
    ("SK 5x5x5 branch", spconv.SubMConv3d, 5, 2, False),
    ("shared_conv, SeparateHead 3x3", spconv.SubMConv2d, 3, 1, True),
]


@pytest.mark.parametrize("where, cls, kernel, padding, use_bias", SUBM, ids=[s[0] for s in SUBM])
def test_subm_conv_matches_spconv(where, cls, kernel, padding, use_bias):
    ndim = 3 if cls is spconv.SubMConv3d else 2
    x = voxels(GRID_3D if ndim == 3 else GRID_2D, seed=kernel + ndim)
    theirs = spconv_module(cls, kernel, seed=1, padding=padding, bias=use_bias)
    w = released_weights.sparse_conv_weight(weight(theirs))
    assert w.shape == (kernel,) * ndim + (C_IN, C_OUT)
    ours = jax.jit(sparse.subm_conv)(x, jnp.asarray(w), bias(theirs))
    with torch.no_grad():
        expected = theirs(spconv_tensor(x))
    assert_same_sites(ours, expected)


def test_subm_1x1_matches_spconv_reading_the_raw_weight_memory():
    # SeparateHead's output conv: spconv's 1x1 path multiplies by weight.view(C_in, C_out), the
    # [C_out, 1, 1, C_in] memory reinterpreted; released_weights.spconv_1x1_weight reads it so.
    x = voxels(GRID_2D, seed=5)
    theirs = spconv_module(spconv.SubMConv2d, 1, seed=2, bias=True)
    w = released_weights.spconv_1x1_weight(weight(theirs))
    ours = fnn.Dense(C_OUT).apply({"params": {"kernel": w, "bias": bias(theirs)}}, x.features)
    with torch.no_grad():
        expected = theirs(spconv_tensor(x))
    assert_same_sites(x.replace(features=jnp.where(x.mask[:, None], ours, 0)), expected)
    # The transposed reading, which a dense conv would use, is not what spconv computes.
    transposed = released_weights.sparse_conv_weight(weight(theirs)).reshape(C_IN, C_OUT)
    wrong = x.replace(features=x.features @ transposed + bias(theirs))
    with pytest.raises(AssertionError):
        assert_same_sites(wrong, expected)


# (where in the release, spconv class, kernel, stride, padding): every regular sparse conv.
STRIDED = [
    ("conv2, conv3 down: k5 s2 p2", spconv.SparseConv3d, 5, 2, 2),
    ("conv4, conv5, conv6 down: k3 s2 p1", spconv.SparseConv3d, 3, 2, 1),
    ("conv4_bev: (8, 1, 1)", spconv.SparseConv3d, (8, 1, 1), 1, 0),
    ("conv_out (neck): 2D k3 s1 p1", spconv.SparseConv2d, 3, 1, 1),
]


@pytest.mark.parametrize("where, cls, kernel, stride, padding", STRIDED,
                         ids=[s[0] for s in STRIDED])
def test_strided_sparse_conv_matches_spconv(where, cls, kernel, stride, padding):
    ndim = 3 if cls is spconv.SparseConv3d else 2
    grid = GRID_3D if ndim == 3 else GRID_2D
    x = voxels(grid, seed=11 + stride + ndim)
    theirs = spconv_module(cls, kernel, seed=3, stride=stride, padding=padding, bias=False)
    w = released_weights.sparse_conv_weight(weight(theirs))
    conv = functools.partial(sparse.sparse_conv, stride=stride, padding=padding,
                             out_capacity=2 * int(np.prod(grid)))
    ours, overflow = jax.jit(conv)(x, jnp.asarray(w))
    with torch.no_grad():
        expected = theirs(spconv_tensor(x))
    assert int(overflow) == 0
    assert tuple(ours.spatial_shape) == tuple(expected.spatial_shape)
    assert_same_sites(ours, expected)


# --- c. Batch norm in eval mode, the released eps and momentum ---------------------------------

NORMS = [  # (which, torch module, our eps, our momentum)
    ("norm_fn: BatchNorm1d(eps=1e-3, momentum=0.01)",
     functools.partial(nn.BatchNorm1d, eps=1e-3, momentum=0.01),
     MODEL.bn_epsilon, MODEL.bn_momentum),
    ("BatchNorm1d defaults (eps=1e-5, momentum=0.1)", nn.BatchNorm1d,
     MODEL.plain_bn_epsilon, MODEL.plain_bn_momentum),
]


def batch_norm_pair(make_torch, epsilon, momentum, channels=7, seed=0):
    theirs = randomize(make_torch(channels), seed)
    # Small running variances make eps visible: 1e-3 against 1e-5 shifts outputs by ~1e-2.
    with torch.no_grad():
        theirs.running_var.mul_(0.01)
    state = {k: v.numpy() for k, v in theirs.state_dict().items()}
    variables = {c: {"BatchNorm_0": {k: v for k, v in entries.items()}} for c, entries in (
        ("params", {"scale": state["weight"], "bias": state["bias"]}),
        ("batch_stats", {"mean": state["running_mean"], "var": state["running_var"]}))}
    return theirs, MaskedBatchNorm(momentum=momentum, epsilon=epsilon), variables


@pytest.mark.parametrize("which, make_torch, epsilon, momentum", NORMS, ids=[n[0] for n in NORMS])
def test_batch_norm_in_eval_mode_matches_torch(which, make_torch, epsilon, momentum):
    theirs, ours, variables = batch_norm_pair(make_torch, epsilon, momentum)
    assert theirs.eps == epsilon and theirs.momentum == pytest.approx(1 - momentum)
    x = np.random.default_rng(1).normal(size=(40, 7)).astype(np.float32)
    mask = np.arange(40) < 31
    got = ours.apply(variables, x, mask, train=False)
    with torch.no_grad():
        expected = theirs(torch.from_numpy(x[mask])).numpy()
    error = max_error(got[mask], expected)
    print(f"max abs error {error:.1e}")
    assert error < TOLERANCE
    assert not np.any(np.asarray(got)[~mask])
    # The other eps is far off: the test sees eps.
    other = MaskedBatchNorm(momentum=momentum, epsilon=1e-3 if epsilon != 1e-3 else 1e-5)
    assert max_error(other.apply(variables, x, mask, train=False)[mask], expected) > 1e-3


@pytest.mark.parametrize("which, make_torch, epsilon, momentum", NORMS, ids=[n[0] for n in NORMS])
def test_batch_norm_update_uses_the_released_momentum(which, make_torch, epsilon, momentum):
    # What fine-tuning from the release would do. The running mean updates as torch's; the running
    # variance takes the biased batch variance (masked_moments), torch the unbiased one, so the
    # batch's share differs by n / (n - 1): 3 % at n = 31 rows, nothing at inference.
    theirs, ours, variables = batch_norm_pair(make_torch, epsilon, momentum)
    old_var = theirs.running_var.clone().numpy()
    x = np.random.default_rng(2).normal(size=(40, 7)).astype(np.float32)
    mask, n = np.arange(40) < 31, 31
    _, state = ours.apply(variables, x, mask, train=True, mutable=["batch_stats"])
    theirs.train()
    with torch.no_grad():
        theirs(torch.from_numpy(x[mask]))
    stats = state["batch_stats"]["BatchNorm_0"]
    assert max_error(stats["mean"], theirs.running_mean.numpy()) < 1e-6
    torch_batch_var = (theirs.running_var.numpy() - momentum * old_var) / (1 - momentum)
    assert max_error(stats["var"], momentum * old_var + (1 - momentum) * torch_batch_var
                     * (n - 1) / n) < 1e-6


# --- a. The 2D neck and heads against torch modules declared as the release's ------------------

HEAD_KEY = {name: released_weights.HEAD_NAMES.get(name, name) for name in HEAD_WIDTHS}


class ReleasedNeck(nn.Module):
    """VoxelResBackBone8xVoxelNeXtEffv2Next4's conv_out and shared_conv, with their names."""

    def __init__(self, c=WIDTH):
        super().__init__()
        self.conv_out = spconv.SparseSequential(
            spconv.SparseConv2d(c, c, 3, stride=1, padding=1, bias=False),
            nn.BatchNorm1d(c, eps=1e-3, momentum=0.01), nn.ReLU())
        self.shared_conv = spconv.SparseSequential(
            spconv.SubMConv2d(c, c, 3, stride=1, padding=1, bias=True), nn.BatchNorm1d(c),
            nn.ReLU())

    def forward(self, x):
        return self.shared_conv(self.conv_out(x))


class ReleasedHead(nn.Module):
    """SeparateHead(384, HEAD_DICT + hm, kernel_size=3, use_bias=True), num_conv 2: per head a
    SubMConv2d k3 with bias, BatchNorm1d, ReLU, then a SubMConv2d 1x1 with bias."""

    def __init__(self, c=WIDTH):
        super().__init__()
        for name, width in HEAD_WIDTHS.items():
            key = HEAD_KEY[name]
            setattr(self, key, nn.Sequential(
                spconv.SparseSequential(
                    spconv.SubMConv2d(c, c, 3, padding=1, bias=True, indice_key=key),
                    nn.BatchNorm1d(c), nn.ReLU()),
                spconv.SubMConv2d(c, width, 1, bias=True, indice_key=key + "out")))

    def forward(self, x):
        return {name: getattr(self, HEAD_KEY[name])(x).features for name in HEAD_WIDTHS}


def converted(state_dict, part) -> dict:
    """The variables of `part` ("neck", "heads") that released_weights builds from the keys."""
    flat = {(e.collection, *e.path[1:]): e.build([state_dict[k] for k in e.sources])
            for e in released_weights.mapping() if e.path[0] == part}
    return {c: released_weights._nest({p[1:]: v for p, v in flat.items() if p[0] == c})
            for c in ("params", "batch_stats")}


@functools.cache
def neck_and_heads():
    """(BEV input, torch neck output, torch head outputs, our neck output, our head outputs)."""
    neck, head = randomize(ReleasedNeck(), seed=4), randomize(ReleasedHead(), seed=5)
    state = {**{f"backbone_3d.{k}": v.numpy() for k, v in neck.state_dict().items()},
             **{f"dense_head.heads_list.0.{k}": v.numpy() for k, v in head.state_dict().items()}}
    # Active BEV sites as the fused BEV has them: a few clusters, so the SubM 3x3 taps are filled.
    x = random_voxels(7, spatial_shape=(12, 14), batch_size=2, num_active=50, capacity=128,
                      channels=WIDTH)
    capacity = 2 * 12 * 14
    norm = functools.partial(MaskedBatchNorm, momentum=MODEL.bn_momentum,
                             epsilon=MODEL.bn_epsilon)
    plain = functools.partial(MaskedBatchNorm, momentum=MODEL.plain_bn_momentum,
                              epsilon=MODEL.plain_bn_epsilon)
    our_neck = Neck(WIDTH, capacity, norm=norm_by_name(norm, subm_bn=plain))
    our_heads = Heads(WIDTH, norm=plain)
    neck_vars, head_vars = converted(state, "neck"), converted(state, "heads")
    y, overflow, neighbors = jax.jit(functools.partial(our_neck.apply, train=False))(
        neck_vars, x)
    assert int(overflow) == 0
    for module, variables, args in ((our_neck, neck_vars, (x,)),
                                    (our_heads, head_vars, (y, neighbors))):
        init = jax.eval_shape(functools.partial(module.init, train=False), jax.random.key(0),
                              *args)
        assert jax.tree.structure(init) == jax.tree.structure(variables)
    outputs = jax.jit(functools.partial(our_heads.apply, train=False))(head_vars, y, neighbors)
    with torch.no_grad():
        their_y = neck(spconv_tensor(x))
        their_outputs = head(their_y)
    return x, their_y, their_outputs, y, outputs


def test_neck_matches_the_released_conv_out_and_shared_conv():
    _, their_y, _, y, _ = neck_and_heads()
    assert 0 < float(np.abs(their_y.features.numpy()).mean()) < 10   # O(1), not all ReLU'd away
    assert_same_sites(y, their_y)


@pytest.mark.parametrize("name", list(HEAD_WIDTHS))
def test_head_matches_the_released_separate_head(name):
    _, their_y, their_outputs, y, outputs = neck_and_heads()
    our_coords, ours = by_site(*valid_rows(y.replace(features=outputs[name])))
    their_coords, theirs = by_site(their_y.indices.numpy(), their_outputs[name].numpy())
    np.testing.assert_array_equal(our_coords, their_coords)
    assert ours.shape[1] == HEAD_WIDTHS[name]
    error = max_error(ours, theirs)
    print(f"max abs error {error:.1e} over {ours.shape} (max |value| {np.abs(theirs).max():.2f})")
    assert error < TOLERANCE
