"""The authors' released checkpoint (an OpenPCDet state dict of the model of
kp_effv2next4_voxelnext_iou_aug_bev_channel.yaml) as this project's variables.

    variables = convert(state_dict, expected)   # state_dict: {name: np.ndarray}
    # expected: the released-layout model's variables as arrays or jax.ShapeDtypeStruct
    # (experiments/configs/voxelkp_released.py); variables: {"params", "batch_stats"} of float32

Every released key maps to exactly one variable (`mapping()`), or is one of UNUSED; every variable
of `expected` is filled; anything else is a ValueError naming the key. Layouts:
- spconv 2.x sparse convs store [C_out, *kernel, C_in] (KRSC), the project [*kernel, C_in, C_out]
  with the same kernel axes: (z, y, x) in 3D, (y, x) in 2D, as both index voxels (b, z, y, x).
- spconv's 1x1 convs (the heads' outputs) multiply by the raw weight memory read as
  [C_in, C_out] (spconv.pytorch.conv, `conv1x1` with FILTER_HWIO False) rather than transposing
  it, so the trained numbers are reshaped, not transposed.
- nn.Linear [out, in] -> Dense [in, out].
- BatchNorm1d weight, bias, running_mean, running_var -> scale, bias, mean, var. PyTorch keeps
  the unbiased batch variance in running_var and normalises by `running_var + eps` at inference;
  MaskedBatchNorm normalises by `var + eps` the same way, so the statistics copy unchanged. The
  eps and momentum of each layer are the model config's (`bn_*` for OpenPCDet's norm_fn,
  `plain_bn_*` for BatchNorm1d's defaults; experiments/configs/default.py RELEASED_MODEL).
- Blocks a stage scans (voxelkp_jax.nn.stage) stack their repeats on a leading axis; the heads'
  3x3 convs are one conv whose output channels are the heads' side by side (HEAD_WIDTHS order).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np

from voxelkp_jax.model.predictions import HEAD_WIDTHS

# Released keys that hold no variable of this project, and why.
UNUSED = {
    "global_step": "Detector3DTemplate's training step counter",
    "num_batches_tracked": "BatchNorm1d's update count; only used with momentum=None",
}
HEAD_NAMES = {"vis": "kp_vis"}          # this project's head name -> the release's
_BACKBONE, _HEAD = "backbone_3d", "dense_head.heads_list.0"
# Stage name -> (kinds of its voxel_conv blocks in order); the attention blocks of conv5 and conv6
# alternate with SSK blocks (VoxelResBackBone8xVoxelNeXtEffv2Next4).
_STAGES = {"conv3": ("ssk", "ssk"), "conv4": ("ssk", "ssk"),
           "conv5": ("ssk", "box", "ssk", "box"), "conv6": ("ssk", "box", "ssk", "box")}


def sparse_conv_weight(w: np.ndarray) -> np.ndarray:
    """spconv [C_out, *kernel, C_in] -> [*kernel, C_in, C_out]."""
    return np.moveaxis(w, 0, -1)


def spconv_1x1_weight(w: np.ndarray) -> np.ndarray:
    """spconv 1x1 conv [C_out, 1, .., 1, C_in] -> the [C_in, C_out] its forward reads (its raw
    memory, reshaped)."""
    return np.ascontiguousarray(w).reshape(w.shape[-1], w.shape[0])


def linear_weight(w: np.ndarray) -> np.ndarray:
    """nn.Linear [out, in] -> Dense [in, out]."""
    return w.T


def same(w: np.ndarray) -> np.ndarray:
    return w


@dataclasses.dataclass(frozen=True)
class Entry:
    """One variable: `path` in `collection`, from the released `sources` (each through
    `convert`), stacked on a new leading axis (scanned repeats), concatenated on the last
    (`concat`: the fused heads), or the one source as it is."""

    collection: str
    path: tuple[str, ...]
    sources: tuple[str, ...]
    convert: Callable[[np.ndarray], np.ndarray] = same
    concat: bool = False

    def build(self, arrays: list[np.ndarray]) -> np.ndarray:
        converted = [self.convert(a) for a in arrays]
        if self.concat:
            return np.concatenate(converted, axis=-1)
        return np.stack(converted) if len(converted) > 1 else converted[0]


def _keys(prefixes: tuple[str, ...], name: str) -> tuple[str, ...]:
    return tuple(f"{p}.{name}" for p in prefixes)


def _batch_norm(path, prefixes, concat=False) -> Iterator[Entry]:
    bn = (*path, "BatchNorm_0")
    for collection, ours, theirs in (("params", "scale", "weight"), ("params", "bias", "bias"),
                                     ("batch_stats", "mean", "running_mean"),
                                     ("batch_stats", "var", "running_var")):
        yield Entry(collection, (*bn, ours), _keys(prefixes, theirs), concat=concat)


def _conv(path, prefixes, bias=False, convert=sparse_conv_weight, concat=False
          ) -> Iterator[Entry]:
    yield Entry("params", (*path, "kernel"), _keys(prefixes, "weight"), convert, concat)
    if bias:
        yield Entry("params", (*path, "bias"), _keys(prefixes, "bias"), concat=concat)


def _linear(path, prefixes, bias=True) -> Iterator[Entry]:
    yield from _conv(path, prefixes, bias, linear_weight)


def _conv_bn(path, conv, bn, bias=False) -> Iterator[Entry]:
    """A SubMBN (`path`/conv, `path`/bn) from released conv and BN modules."""
    yield from _conv((*path, "conv"), conv, bias)
    yield from _batch_norm((*path, "bn"), bn)


def _residual(path, prefixes) -> Iterator[Entry]:
    """SparseBasicBlock (bias=None, so its convs have a bias) -> ResidualBlock."""
    for i in (1, 2):
        yield from _conv_bn((*path, f"conv{i}"), _keys(prefixes, f"conv{i}"),
                            _keys(prefixes, f"bn{i}"), bias=True)


def _ssk(path, prefixes) -> Iterator[Entry]:
    """SparseSKBlock -> SSKBlock."""
    yield from _residual(path, prefixes)
    sk = _keys(prefixes, "sk")
    for i, k in ((1, 3), (2, 5)):
        yield from _conv_bn((*path, "sk", f"branch{k}"), _keys(sk, f"conv{i}"),
                            _keys(sk, f"bn{i}"))
    yield from _linear((*path, "sk", "squeeze"), _keys(sk, "squeeze.0"), bias=False)
    yield from _batch_norm((*path, "sk", "squeeze_bn"), _keys(sk, "squeeze.1"))
    for k in (3, 5):
        yield from _linear((*path, "sk", f"expand{k}"), _keys(sk, f"excitation{k}"), bias=False)


def _attention(path, prefixes) -> Iterator[Entry]:
    """SparseAttentionBlock (sptr's VarLengthMultiheadSA inside) -> AttentionBlock."""
    inner = _keys(prefixes, "attn.attn")
    for ours, theirs in (("query", "q"), ("key", "k"), ("value", "v"), ("out", "proj")):
        yield from _linear((*path, "attention", ours), _keys(inner, theirs))
    for i in (1, 2):
        for ours, theirs in (("scale", "weight"), ("bias", "bias")):
            yield Entry("params", (*path, f"norm{i}", ours),
                        _keys(prefixes, f"norm{i}.ln.{theirs}"))
    yield from _linear((*path, "mlp1"), _keys(prefixes, "mlp.0"))
    yield from _linear((*path, "mlp2"), _keys(prefixes, "mlp.2"))


def _down(stage: str) -> Iterator[Entry]:
    """post_act_block(conv_type='spconv') -> Stage's down / down_bn."""
    yield from _conv((stage, "down"), (f"{_BACKBONE}.{stage}.0.0",))
    yield from _batch_norm((stage, "down_bn"), (f"{_BACKBONE}.{stage}.0.1",))


def _stage(stage: str, kinds: tuple[str, ...]) -> Iterator[Entry]:
    """conv3..conv6: downsampling, MLPResidual's voxel_conv blocks and point_conv branch."""
    yield from _down(stage)
    residual = f"{_BACKBONE}.{stage}.1"
    unit = kinds[:len(set(kinds))]  # the scanned unit: (ssk,) or (ssk, box)
    for i, kind in enumerate(unit):
        blocks = tuple(f"{residual}.voxel_conv.{j}" for j in range(i, len(kinds), len(unit)))
        yield from (_ssk if kind == "ssk" else _attention)((stage, "blocks", f"block{i}_{kind}"),
                                                           blocks)
    for j in range(3):
        yield from _linear((stage, "mlp_branch", f"linear{j}"),
                           (f"{residual}.point_conv.{3 * j}",))
        yield from _batch_norm((stage, "mlp_branch", f"bn{j}"),
                               (f"{residual}.point_conv.{3 * j + 1}",))


def _heads() -> Iterator[Entry]:
    """SeparateHead's 3x3 SubM (bias), BN, ReLU and 1x1 output per head -> Heads."""
    heads = tuple(f"{_HEAD}.{HEAD_NAMES.get(name, name)}" for name in HEAD_WIDTHS)
    yield from _conv(("heads", "conv"), _keys(heads, "0.0"), bias=True, concat=True)
    yield from _batch_norm(("heads", "bn"), _keys(heads, "0.1"), concat=True)
    for name, head in zip(HEAD_WIDTHS, heads, strict=True):
        yield from _conv(("heads", name), (f"{head}.1",), bias=True, convert=spconv_1x1_weight)


def mapping() -> list[Entry]:
    """Every variable of the released-layout model and the released keys it comes from."""
    backbone = _BACKBONE
    entries = [*_conv_bn(("conv_input",), (f"{backbone}.conv_input.0",),
                         (f"{backbone}.conv_input.1",))]
    entries += _residual(("conv1", "blocks", "block0_res"),
                         (f"{backbone}.conv1.0", f"{backbone}.conv1.1"))
    entries += _down("conv2")
    entries += _residual(("conv2", "blocks", "block0_res"),
                         (f"{backbone}.conv2.1", f"{backbone}.conv2.2"))
    for stage, kinds in _STAGES.items():
        entries += _stage(stage, kinds)
    for r, source in enumerate(("conv4_bev", "conv5_bev", "conv6_bev")):
        entries += _conv(("bev", f"height{r}", "conv"), (f"{backbone}.{source}.0",))
        entries += _batch_norm(("bev", f"height{r}", "bn"), (f"{backbone}.{source}.1",))
    entries += _conv(("neck", "conv"), (f"{backbone}.conv_out.0",))
    entries += _batch_norm(("neck", "bn"), (f"{backbone}.conv_out.1",))
    entries += _conv(("neck", "subm"), (f"{backbone}.shared_conv.0",), bias=True)
    entries += _batch_norm(("neck", "subm_bn"), (f"{backbone}.shared_conv.1",))
    entries += _heads()
    return entries


def unused_reason(key: str) -> str | None:
    """Why a released key holds nothing this project uses, or None if it must be mapped."""
    return UNUSED.get(key) or UNUSED.get(key.rsplit(".", 1)[-1])


def _flat(tree: Mapping[str, Any], prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    flat = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            flat.update(_flat(value, (*prefix, key)))
        else:
            flat[(*prefix, key)] = value
    return flat


def _nest(flat: Mapping[tuple[str, ...], np.ndarray]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for path, value in flat.items():
        node = tree
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = value
    return tree


def convert(state_dict: Mapping[str, np.ndarray], expected: Mapping[str, Any]
            ) -> dict[str, dict[str, Any]]:
    """{"params", "batch_stats"} of float32 arrays from the released `state_dict` ({key: array},
    as the checkpoint's "model_state"), shaped as `expected` (the same two collections of
    arrays or jax.ShapeDtypeStruct). Raises ValueError naming the first key that is unmapped,
    missing or mis-shaped, or a variable of `expected` no released key fills."""
    entries = mapping()
    used = {key for entry in entries for key in entry.sources}
    for key in state_dict:
        if key not in used and unused_reason(key) is None:
            raise ValueError(f"the checkpoint's {key} {tuple(np.shape(state_dict[key]))} maps to "
                             "no variable of the released model; it is not the released VoxelKP")
    wanted = {(c, *path): leaf for c in ("params", "batch_stats")
              for path, leaf in _flat(expected.get(c, {})).items()}
    filled = {}
    for entry in entries:
        target = (entry.collection, *entry.path)
        if target not in wanted:
            raise ValueError(f"variable {'/'.join(target)} (from {entry.sources[0]}) is not in "
                             "the model; build it from experiments/configs/voxelkp_released.py")
        missing = [key for key in entry.sources if key not in state_dict]
        if missing:
            raise ValueError(f"the checkpoint lacks {missing[0]} (for {'/'.join(target)}); it "
                             "is not the released VoxelKP or is incomplete")
        arrays = [np.asarray(state_dict[key], np.float32) for key in entry.sources]
        value = entry.build(arrays)
        if value.shape != tuple(wanted[target].shape):
            raise ValueError(f"the checkpoint's {entry.sources[0]} {arrays[0].shape} does not fit "
                             f"{'/'.join(target)} {tuple(wanted[target].shape)} (converted: "
                             f"{value.shape})")
        filled[target] = value
    unfilled = sorted(set(wanted) - set(filled))
    if unfilled:
        raise ValueError(f"no released key fills {'/'.join(unfilled[0])} (and "
                         f"{len(unfilled) - 1} more variables)")
    return {c: _nest({t[1:]: v for t, v in filled.items() if t[0] == c})
            for c in ("params", "batch_stats")}
