"""Shared base config: the paper's VoxelKP on Waymo (docs/design.md, Voxelization and
Network). Other configs start
here and change only what differs. The returned config is locked: a misspelt key raises instead of
being silently added, on the command line (`--config.model.atention=box`) and in code.

Every command without `--config` uses it, e.g. `python -m experiments.bench.model` (the paper's
model; docs/performance.md). As a training run it is `voxelkp_waymo.py` (that file's docstring has
the command and the paper's expected result).
"""

import ml_collections

from voxelkp_jax.data.transforms import augment_config
from voxelkp_jax.data.waymo_grid import WAYMO_POINT_RANGE, WAYMO_VOXEL_SIZE
from voxelkp_jax.metrics import DEFAULT_PCK_THRESHOLDS, PEM_PENALTY
from voxelkp_jax.synthetic import synthetic_config


def data_config() -> ml_collections.ConfigDict:
    """Voxelization (docs/design.md, Voxelization): grid 1504 x 1504 x 60, sparse shape
    (61, 1504, 1504)."""
    return ml_collections.ConfigDict(dict(
        point_range=WAYMO_POINT_RANGE,                       # x0, y0, z0, x1, y1, z1 (metres)
        voxel_size=WAYMO_VOXEL_SIZE,
        max_points_per_voxel=5,
        point_features="absolute",                           # x, y channels: "absolute" means
                                                             # (MeanVFE, released) or
                                                             # "voxel_offsets" from the centres
        max_voxels=150_000,                                  # voxel capacity per frame
    ))


def model_config() -> ml_collections.ConfigDict:
    """The network (docs/design.md, Network and Heads); every paper ablation is one of the
    switches marked [ablation]."""
    return ml_collections.ConfigDict(dict(
        stem_channels=32,                 # conv_input and conv1
        conv2_channels=64,
        stem_blocks=2,                    # residual blocks in conv1 and in conv2
        stage_channels=(128, 256, 256, 256),          # conv3..conv6
        stage_down_kernels=(5, 3, 3, 3),              # stride 2, padding kernel // 2
        block_layout="released",          # "released", "paper", or "ssk,ssk;ssk,ssk;ssk,attn,..;.."
        ssk=True,                         # [ablation] SSK blocks; False: plain residual blocks
        squeeze_ratio=0.25,               # SSK Z / C: paper 0.25, released code 1/8 (below)
        attention="box",                  # [ablation] "box", "stratified" or "none"
        attention_heads=4,
        box_size=(6, 6, 6),               # voxels of the stage per box axis (z, y, x)
        stratified_window=(12, 12, 12),   # stratified attention's wider window, voxels
        stratified_pool_stride=2,         # its far keys: mean of each 2x2x2 cell
        hybrid=True,                      # [ablation] per-voxel MLP branch beside each stage
        hybrid_layers=3,
        bev="spatial",                    # [ablation] "spatial", "voxelnext" or "naive3d"
        # [ablation] True: height encoding 256 -> compensated_channels, then the neck and heads at
        # their widths; False: all three at the fused stages' width (256), as released.
        channel_compensation=True,
        compensated_channels=384,
        height_weights=(1.0, 2.0, 3.0),   # conv4, conv5, conv6: released 1/2/3; paper normalised
                                          # height (r + 1) / 3 is (1/3, 2/3, 1)
        neck_channels=384,
        head_channels=384,
        # Not in the paper or the released model: SECOND's 2-bin classifier of the heading's half
        # turn (head "dir", loss.direction_weight), which decides front from back at decoding.
        direction_classifier=False,
        # Rows per frame kept after each strided conv, the fused BEV and the neck's dilating conv;
        # the model compiles these times the frames of one application (`build_model`'s
        # batch_size). A procedural full-range frame (150k points, 59k voxels) needs conv2 156k,
        # conv3 97k, conv4 25k, conv5 7.7k, conv6 1.8k, neck 15k (`experiments.bench.model` prints
        # these counts); the sizes below leave room for the denser real frames (~91k voxels,
        # docs/design.md, Voxelization).
        capacities=dict(conv2=250_000, conv3=150_000, conv4=45_000, conv5=16_000, conv6=5_000,
                        bev=20_000, neck=30_000),
        bn_momentum=0.99,                 # Flax sense; PyTorch momentum 0.01
        bn_epsilon=1e-3,                  # (the drivers share BN statistics across devices)
        # The batch norms of the SK squeeze, the hybrid branch, the neck's SubM and the heads,
        # which the release builds with PyTorch's defaults (RELEASED_MODEL); the paper names none.
        plain_bn_momentum=0.99,
        plain_bn_epsilon=1e-3,
        squeeze_norm="batch",             # SSK squeeze: "batch" over the frames (paper, released)
                                          # or "layer": each frame alone (no 2-frame statistics)
        # The SK conv's large branch: kernel 5 (paper, released), or kernel 3 at dilation 2,
        # SKNet's cheaper form of it (the same 5-voxel reach, 27 taps instead of 125).
        ssk_large_kernel=5,
        ssk_large_dilation=1,
        # Not in the paper or the released model: a per-row body-part classifier on this
        # stage's output ("conv2".."conv6"; "" for none), trained by loss.part_weight
        # (voxelkp_jax.train.parts).
        part_stage="",
        # Not in the paper or the released model: "heading" regresses the keypoints' offsets in
        # each row's own regressed heading frame (voxelkp_jax.model.heads, keypoint_frame),
        # "detached_heading" the same with no gradient into the heading; "vehicle" as released.
        keypoint_frame="vehicle",
        block_conv_bias=False,            # bias in the residual / SSK blocks' SubM convs
        hybrid_bias=False,                # bias in the hybrid branch's Linears
    ))


# What the authors' released model (voxelkp_checkpoint.pth, experiments.import_released) differs
# in from the paper's reading (docs/design.md, Network: paper and release).
RELEASED_MODEL = dict(
    squeeze_ratio=1 / 8,                  # SparseSKConv(ratio=8): C // 8
    block_conv_bias=True,                 # SparseBasicBlock(bias=None) -> bias=True
    hybrid_bias=True,                     # MLPResidual's nn.Linear(planes, planes)
    plain_bn_momentum=0.9,                # nn.BatchNorm1d's momentum 0.1
    plain_bn_epsilon=1e-5,                # and eps
)


def train_config() -> ml_collections.ConfigDict:
    """The training recipe (docs/design.md, Training): AdamW, one-cycle schedule, clipping."""
    return ml_collections.ConfigDict(dict(
        num_steps=100_000,                # optimizer steps; the schedule spans exactly these
        batch_size=2,                     # frames per device (the paper trains 2 per device)
        driver="jit",                     # "jit" (sharded batch), "pmap" or "shard_map"
        seed=0,                           # parameter initialisation and the step RNG
        peak_learning_rate=0.003,
        div_factor=10.0,                  # the schedule starts at peak / div_factor
        final_div_factor=1e4,             # and ends at peak / div_factor / final_div_factor
        pct_start=0.4,                    # fraction of num_steps spent rising to the peak
        beta1_max=0.95,                   # Adam beta1 at the start and the end of the cycle
        beta1_min=0.85,                   # beta1 at the learning-rate peak
        beta2=0.99,
        adam_epsilon=1e-8,                # PyTorch's and optax's default, as the released code
        weight_decay=0.01,                # decoupled (AdamW), scaled by the learning rate
        grad_clip_norm=10.0,              # global gradient norm clip
        # What the backward recomputes instead of keeping (voxelkp_jax.nn.remat): "none",
        # "blocks" (each downsampling conv, block, branch and head) or "stages";
        # docs/performance.md, Training memory.
        # "none" until the step time and memory of each are measured (bench.train --settings)
        remat="none",
        compute_dtype="float32",          # the network's arithmetic: "float32" or "bfloat16"
                                          # (parameters, optimizer, BN statistics, losses: float32)
    ))


def input_config() -> ml_collections.ConfigDict:
    """The dataset, its splits, batching and augmentation (docs/design.md, Data)."""
    return ml_collections.ConfigDict(dict(
        dataset="synthetic",              # "synthetic": procedural splits made on first use;
                                          # "folder": existing data_dir/train and data_dir/val
        data_dir="data/synthetic",        # holds the train/ and val/ dataset folders
        train_frames=2000,                # synthetic: frames generated per split
        val_frames=200,
        train_seed=1,                     # synthetic: different seeds share no frame
        val_seed=2,
        generator_workers=1,              # processes generating procedural frames
        synthetic=synthetic_config(),     # the generator's settings, with its lidar's
        point_capacity=200_000,           # points per frame before voxelization; more are counted
        max_objects=32,                   # boxes per frame; more are counted
        augment_enabled=True,
        augment=augment_config(),         # the paper's numbers
        prefetch=2,                       # batches prepared ahead by the input thread
        frame_workers=1,                  # threads reading and augmenting a batch's frames
        waymo=waymo_config(),             # how experiments.convert_waymo reads Waymo segments
    ))


def waymo_config() -> ml_collections.ConfigDict:
    """What `experiments.convert_waymo` keeps of a Waymo v2 segment (docs/design.md, Data)."""
    return ml_collections.ConfigDict(dict(
        lasers=(1, 2, 3, 4, 5),           # laser names: 1 TOP, 2 FRONT, 3 SIDE_LEFT, 4 SIDE_RIGHT,
                                          # 5 REAR
        returns=(1,),                     # range image returns (1, 2)
        keypoint_frames_only=True,        # the paper trains and evaluates on labelled frames
        ego_motion_correction=False,      # TOP lidar's per-pixel poses (lidar_pose, vehicle_pose)
        drop_no_label_zone=False,         # True: drop no-label-zone points (OpenPCDet's default)
    ))


def run_config() -> dict:
    """How a training run reports and saves itself (added to `config.train`)."""
    return dict(
        log_every=50,                     # steps between metrics.jsonl / TensorBoard records
        checkpoint_every=1000,            # steps between checkpoints (and one at the end)
        keep_checkpoints=3,               # latest checkpoints kept, besides the best
    )


def eval_config() -> ml_collections.ConfigDict:
    """Scoring, by the validation during and after training and by `experiments.score`
    (docs/design.md, Metrics)."""
    return ml_collections.ConfigDict(dict(
        every=1000,                       # steps between validations (0: only at the end)
        frames=0,                         # validation frames used (0: all)
        matcher="mean_error",             # "mean_error" (official PEM matcher) or "box_iou"
        pem_penalty=PEM_PENALTY,          # PEM's C in metres (also the matcher's distance)
        iou_threshold=0.5,                # IoU a box_iou match needs
        pck_thresholds=DEFAULT_PCK_THRESHOLDS,   # metres; PCK columns of the per-part table
    ))


def loss_config() -> ml_collections.ConfigDict:
    """Targets and losses (docs/design.md, Targets and losses). The total is
    heatmap_weight * heatmap + regression_scale * (box_weight * box + keypoint_weight * keypoints)
    + visibility_weight * visibility + iou_weight * iou + diou_weight * diou
    + skeleton_weight * skeleton: with these numbers the paper's heatmap + (box + keypoints) / 2
    + visibility + iou + DIoU + skeleton."""
    return ml_collections.ConfigDict(dict(
        gaussian_overlap=0.1,             # CenterNet gaussian_radius min_overlap
        gaussian_min_radius=2,            # head cells, after flooring
        gaussian_centre="centre_and_positive",   # each Gaussian around the exact centre and
                                          # the positive voxel (released); "positive": around
                                          # the positive voxel alone (CenterPoint's)
        focal_alpha=2.0,
        focal_beta=4.0,
        heatmap_clamp=1e-4,               # sigmoid clamped to [clamp, 1 - clamp]
        heatmap_weight=1.0,
        regression_scale=0.5,             # the paper's (box + keypoints) / 2
        box_weight=2.0,
        keypoint_weight=2.0,
        # wrists (5, 6) and ankles (11, 12) weigh 3
        keypoint_weights=(1.0, 1.0, 1.0, 1.0, 1.0, 3.0, 3.0, 1.0, 1.0, 1.0, 1.0, 3.0, 3.0, 1.0),
        mask_missing_keypoints=False,     # released code: regress missing keypoints to the centre;
                                          # True drops them from the keypoint loss (the skeleton
                                          # loss always skips bones with a missing end)
        visibility_weight=1.0,
        iou_weight=1.0,
        diou_weight=2.0,
        direction_weight=0.2,             # cross-entropy of the "dir" head (SECOND's 0.2), when
                                          # model.direction_classifier is on
        dense_regression=False,           # box, keypoint, visibility and direction terms at every
                                          # row of an object's Gaussian, weighted (TTFNet); the
                                          # released code trains them at the positive row only
        diou="axis_aligned",              # released: boxes read axis-aligned, no heading gradient;
                                          # "rotated": rotated boxes (heading through atan2)
        skeleton="huber",                 # "huber" per object (paper); "batch_mean" L1 (released)
        skeleton_huber_delta=1.0,         # metres
        skeleton_weight=1.0,
        part_weight=0.0,                  # cross-entropy of model.part_stage's part classes
        part_radius=0.5,                  # metres: rows farther from every keypoint: background
    ))


def decode_config(data: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Head outputs to humans (docs/design.md, Decoding); the centre range follows
    `data.point_range`."""
    return ml_collections.ConfigDict(dict(
        top_k=500,                 # voxels per sample by heatmap
        score_threshold=0.3,       # on the heatmap sigmoid (VoxelNeXt's Waymo config: 0.1)
        iou_rectify=0.68,          # a in hm^(1 - a) * iou^a
        peak_filter=False,         # keep only the best score near each decoded centre (the
                                   # released max-pool head, voxelnext_head_maxpool.py); the
                                   # released VoxelKP head does not
        peak_cell=0.2,             # metres: the peak filter's grid of decoded centres
        peak_kernel=3,             # cells: the peak filter's max-pool window (odd)
        nms_iou=0.8,               # rotated BEV IoU above which the lower score is dropped
        nms_pre=2048,              # candidates entering NMS (at most top_k take part)
        nms_post=200,              # kept by NMS
        max_humans=200,            # Detections rows per sample, at most nms_post
        point_range=data.get_ref("point_range"),
    ))


def get_config() -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.data = data_config()
    config.model = model_config()
    config.train = train_config()
    config.train.update(run_config())
    config.input = input_config()
    config.eval = eval_config()
    config.loss = loss_config()
    config.decode = decode_config(config.data)
    config.lock()
    return config
