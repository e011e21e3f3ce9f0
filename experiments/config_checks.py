"""Every setting of the run config checked before a command does anything: `problems(config)`
lists each value out of range, and `check(config)` raises one ConfigError naming them all.

`experiments.run_config` calls `check` on every config it loads (`load_config`, and every
command's `--config` flag through `cli.parse_flags`), so train, eval, predict, export, probe,
crop_task, make_synthetic, the bench commands and each run of a sweep refuse a bad value before
they write anything or compile a program.

The ranges are those of `experiments/configs/default.py`, whose comments say what each setting
means, and of the code that reads it: the choices of a string setting are the constants that code
keeps (`inputs.DATASET_KINDS`, `step.DRIVERS`, `matching.MATCHERS`, ...); the procedural generator
(`input.synthetic`), the augmentation (`input.augment`) and the block layout
(`model.block_layout`) are checked by the checks of the code that reads them
(`check_synthetic_config`, `check_augment_config`, `voxelkp.stage_blocks`). A new setting needs a
rule in `RULES` (a test fails until it has one).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable

import ml_collections

from voxelkp_jax.data.transforms import check_augment_config
from voxelkp_jax.inputs import DATASET_KINDS
from voxelkp_jax.keypoints import NUM_KEYPOINTS
from voxelkp_jax.metrics.matching import MATCHERS
from voxelkp_jax.model.heads import KEYPOINT_FRAMES
from voxelkp_jax.model.voxelkp import (
    ATTENTION_KINDS,
    PART_STAGES,
    SQUEEZE_NORMS,
    STAGE_NAMES,
    stage_blocks,
)
from voxelkp_jax.nn.bev import BEV_MODES
from voxelkp_jax.nn.remat import REMAT_KINDS
from voxelkp_jax.sparse.voxelize import POINT_FEATURES
from voxelkp_jax.synthetic import check_synthetic_config
from voxelkp_jax.train.losses import DIOU_KINDS, SKELETON_LOSSES
from voxelkp_jax.train.step import COMPUTE_DTYPES, DRIVERS
from voxelkp_jax.train.targets import GAUSSIAN_CENTRES

Rule = Callable[[object], str | None]  # a value -> what is wrong with it, or None


class ConfigError(ValueError):
    """Settings out of range (a user error: reported in one line, all of them)."""


def _number(value) -> bool:
    return (isinstance(value, numbers.Real) and not isinstance(value, bool)
            and math.isfinite(value))


def _range(low: float = -math.inf, high: float = math.inf, *, low_open: bool = False,
           high_open: bool = False, integer: bool = False) -> Rule:
    kind = "an integer" if integer else "a number"
    bounds = []
    if low > -math.inf:
        bounds.append(f"{'>' if low_open else '>='} {low:g}")
    if high < math.inf:
        bounds.append(f"{'<' if high_open else '<='} {high:g}")
    wanted = f"{kind} {' and '.join(bounds)}" if bounds else kind

    def rule(value):
        fits = (_number(value) and (not integer or isinstance(value, numbers.Integral))
                and (value > low if low_open else value >= low)
                and (value < high if high_open else value <= high))
        return None if fits else f"must be {wanted} (got {value!r})"
    return rule


def _at_least(low: int) -> Rule:
    return _range(low, integer=True)


_POSITIVE = _range(0.0, low_open=True)
_NON_NEGATIVE = _range(0.0)
_FRACTION = _range(0.0, 1.0)
_FINITE = _range()
_SEED = _at_least(0)


def _one_of(choices) -> Rule:
    choices = tuple(choices)
    return lambda value: None if value in choices else f"must be one of {choices} (got {value!r})"


def _each(rule: Rule, length: int | None = None, what: str = "values") -> Rule:
    """A sequence of `length` (any, at least one, if None) values each fitting `rule`."""
    def check(value):
        values = tuple(value) if isinstance(value, (list, tuple)) else None
        if values is None or (len(values) != length if length else not values):
            return f"must be {length or 'one or more'} {what} (got {value!r})"
        wrong = [problem for v in values if (problem := rule(v))]
        return f"each {wrong[0]}" if wrong else None
    return check


def _subset(choices) -> Rule:
    return _each(_one_of(choices))


def _odd_at_least_one(value):
    fits = isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= 1
    return None if fits and value % 2 else f"must be an odd integer >= 1 (got {value!r})"


def _boolean(value):
    return None if isinstance(value, bool) else f"must be True or False (got {value!r})"


def _text(value):
    return None if isinstance(value, str) and value else f"must be a non-empty text (got {value!r})"


_ANY = ("synthetic", "augment")  # input sections checked as a whole by their classes (_SECTIONS)

RULES: dict[str, Rule] = {
    "data.point_range": _each(_FINITE, 6, "numbers (x0, y0, z0, x1, y1, z1)"),
    "data.voxel_size": _each(_POSITIVE, 3, "numbers"),
    "data.max_points_per_voxel": _at_least(1),
    "data.point_features": _one_of(POINT_FEATURES),
    "data.max_voxels": _at_least(1),
    "model.stem_channels": _at_least(1),
    "model.conv2_channels": _at_least(1),
    "model.stem_blocks": _at_least(1),
    "model.stage_channels": _each(_at_least(1), len(STAGE_NAMES), "integers"),
    "model.stage_down_kernels": _each(_at_least(1), len(STAGE_NAMES), "integers"),
    "model.block_layout": _text,
    "model.ssk": _boolean,
    "model.squeeze_ratio": _range(0.0, 1.0, low_open=True),
    "model.attention": _one_of(ATTENTION_KINDS),
    "model.squeeze_norm": _one_of(SQUEEZE_NORMS),
    "model.ssk_large_kernel": _odd_at_least_one,
    "model.ssk_large_dilation": _at_least(1),
    "model.part_stage": _one_of(PART_STAGES),
    "model.keypoint_frame": _one_of(KEYPOINT_FRAMES),
    "model.attention_heads": _at_least(1),
    "model.box_size": _each(_at_least(1), 3, "integers"),
    "model.stratified_window": _each(_at_least(1), 3, "integers"),
    "model.stratified_pool_stride": _at_least(1),
    "model.hybrid": _boolean,
    "model.hybrid_layers": _at_least(1),
    "model.bev": _one_of(BEV_MODES),
    "model.channel_compensation": _boolean,
    "model.compensated_channels": _at_least(1),
    "model.height_weights": _each(_FINITE, 3, "numbers"),
    "model.neck_channels": _at_least(1),
    "model.head_channels": _at_least(1),
    "model.direction_classifier": _boolean,
    **{f"model.capacities.{name}": _at_least(1)
       for name in ("conv2", *STAGE_NAMES, "bev", "neck")},
    "model.bn_momentum": _range(0.0, 1.0, high_open=True),
    "model.bn_epsilon": _POSITIVE,
    "model.plain_bn_momentum": _range(0.0, 1.0, high_open=True),
    "model.plain_bn_epsilon": _POSITIVE,
    "model.block_conv_bias": _boolean,
    "model.hybrid_bias": _boolean,
    "train.num_steps": _at_least(1),
    "train.batch_size": _at_least(1),
    "train.driver": _one_of(DRIVERS),
    "train.seed": _SEED,
    "train.peak_learning_rate": _POSITIVE,
    "train.div_factor": _POSITIVE,
    "train.final_div_factor": _POSITIVE,
    "train.pct_start": _range(0.0, 1.0, low_open=True, high_open=True),
    "train.beta1_max": _range(0.0, 1.0, high_open=True),
    "train.beta1_min": _range(0.0, 1.0, high_open=True),
    "train.beta2": _range(0.0, 1.0, high_open=True),
    "train.adam_epsilon": _POSITIVE,
    "train.weight_decay": _NON_NEGATIVE,
    "train.grad_clip_norm": _POSITIVE,
    "train.remat": _one_of(REMAT_KINDS),
    "train.compute_dtype": _one_of(COMPUTE_DTYPES),
    "train.log_every": _at_least(1),
    "train.checkpoint_every": _at_least(1),
    "train.keep_checkpoints": _at_least(1),
    "input.dataset": _one_of(DATASET_KINDS),
    "input.data_dir": _text,
    "input.train_frames": _at_least(1),
    "input.val_frames": _at_least(1),
    "input.train_seed": _SEED,
    "input.val_seed": _SEED,
    "input.generator_workers": _at_least(1),
    "input.point_capacity": _at_least(1),
    "input.max_objects": _at_least(1),
    "input.augment_enabled": _boolean,
    "input.prefetch": _at_least(1),
    "input.frame_workers": _at_least(1),
    "input.waymo.lasers": _subset((1, 2, 3, 4, 5)),
    "input.waymo.returns": _subset((1, 2)),
    "input.waymo.keypoint_frames_only": _boolean,
    "input.waymo.ego_motion_correction": _boolean,
    "input.waymo.drop_no_label_zone": _boolean,
    "eval.every": _at_least(0),
    "eval.frames": _at_least(0),
    "eval.matcher": _one_of(MATCHERS),
    "eval.pem_penalty": _NON_NEGATIVE,
    "eval.iou_threshold": _range(0.0, 1.0, low_open=True),
    "eval.pck_thresholds": _each(_POSITIVE),
    "loss.gaussian_overlap": _range(0.0, 1.0, low_open=True, high_open=True),
    "loss.gaussian_min_radius": _at_least(0),
    "loss.gaussian_centre": _one_of(GAUSSIAN_CENTRES),
    "loss.focal_alpha": _NON_NEGATIVE,
    "loss.focal_beta": _NON_NEGATIVE,
    "loss.heatmap_clamp": _range(0.0, 0.5, low_open=True, high_open=True),
    **{f"loss.{name}": _NON_NEGATIVE
       for name in ("heatmap_weight", "regression_scale", "box_weight", "keypoint_weight",
                    "visibility_weight", "iou_weight", "diou_weight", "direction_weight",
                    "skeleton_weight", "part_weight")},
    "loss.part_radius": _POSITIVE,
    "loss.keypoint_weights": _each(_NON_NEGATIVE, NUM_KEYPOINTS, "numbers"),
    "loss.mask_missing_keypoints": _boolean,
    "loss.dense_regression": _boolean,
    "loss.diou": _one_of(DIOU_KINDS),
    "loss.skeleton": _one_of(SKELETON_LOSSES),
    "loss.skeleton_huber_delta": _POSITIVE,
    "decode.top_k": _at_least(1),
    "decode.score_threshold": _FRACTION,
    "decode.iou_rectify": _FRACTION,
    "decode.peak_filter": _boolean,
    "decode.peak_cell": _POSITIVE,
    "decode.peak_kernel": _odd_at_least_one,
    "decode.nms_iou": _range(0.0, 1.0, low_open=True),
    "decode.nms_pre": _at_least(1),
    "decode.nms_post": _at_least(1),
    "decode.max_humans": _at_least(1),
    "decode.point_range": _each(_FINITE, 6, "numbers"),
}


def _flatten(config: ml_collections.ConfigDict, prefix: str = "") -> dict[str, object]:
    flat = {}
    for key, value in config.items():
        if isinstance(value, ml_collections.ConfigDict) and key not in _ANY:
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _relations(config: ml_collections.ConfigDict) -> list[str]:
    """What single values cannot say: settings that must agree with each other."""
    wrong = []
    point_range = tuple(config.data.point_range)
    if len(point_range) == 6 and all(map(_number, point_range)) and not all(
            point_range[i] < point_range[i + 3] for i in range(3)):
        wrong.append(f"data.point_range must have x0 < x1, y0 < y1 and z0 < z1 (got "
                     f"{point_range!r})")
    fused = tuple(config.model.stage_channels)[-3:]
    if len(set(fused)) > 1:
        wrong.append(f"model.stage_channels: the last three (fused) stages need equal channels "
                     f"(got {tuple(config.model.stage_channels)!r})")
    if _number(config.loss.part_weight) and config.loss.part_weight > 0 \
            and not config.model.part_stage:
        wrong.append(f"loss.part_weight ({config.loss.part_weight}) trains a part classifier, "
                     "but model.part_stage is empty: name the stage it reads (conv2..conv6)")
    voxel = tuple(config.data.voxel_size)
    if config.model.keypoint_frame != "vehicle" and len(voxel) == 3 and voxel[0] != voxel[1]:
        wrong.append(f"model.keypoint_frame {config.model.keypoint_frame!r} turns offsets counted "
                     f"in head cells, which needs square cells: data.voxel_size x and y must be "
                     f"equal (got {voxel!r})")
    decode = config.decode
    if _number(decode.max_humans) and _number(decode.nms_post) and \
            decode.max_humans > decode.nms_post:
        wrong.append(f"decode.max_humans must be at most decode.nms_post ({decode.nms_post}) "
                     f"(got {decode.max_humans})")
    return wrong


def _section_problems(config: ml_collections.ConfigDict) -> list[str]:
    """The checks of the code that reads whole sections."""
    wrong = []
    sections = [("input.synthetic", lambda: check_synthetic_config(config.input.synthetic)),
                ("input.augment", lambda: check_augment_config(config.input.augment))]
    if config.model.attention in ATTENTION_KINDS:  # else reported on its own
        sections.append(("model.block_layout", lambda: stage_blocks(
            config.model.block_layout, ssk=config.model.ssk, attention=config.model.attention)))
    for where, build in sections:
        try:
            build()
        except (TypeError, ValueError) as e:
            wrong.append(f"{where}: {' '.join(str(e).split())}")
    return wrong


def problems(config: ml_collections.ConfigDict) -> list[str]:
    """Every setting out of range, as `"<dotted key> must be ... (got ...)"`; empty if none."""
    flat = _flatten(config)
    wrong = [f"{key} {problem}" for key, value in flat.items()
             if key in RULES and (problem := RULES[key](value))]
    return wrong + _relations(config) + _section_problems(config)


def check(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """`config` if every setting is in range, else ConfigError `config: <problem>; <problem>`."""
    wrong = problems(config)
    if wrong:
        raise ConfigError(f"config: {'; '.join(wrong)}")
    return config
