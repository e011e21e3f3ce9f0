"""The demo: the paper's VoxelKP at a size that trains on 2 CPU cores in about 15 minutes, data
generation and compilation included, on procedural frames made for it.

What is kept of the paper (docs/design.md, Network and Ablations): 0.1 m voxels and the head
stride of 8 (0.8 m head cells), the stem and its k5 s2 conv2, four stages with their strided
convs (k5, k3, k3, k3), SSK blocks (3x3x3 and 5x5x5 branches) in every stage, box attention in
conv5 and conv6, the hybrid per-voxel MLP beside each stage, the spatially aware BEV fusion, the
neck and all heads, every loss term at the paper's weights. The BEV's height encoding is 64
channels wide, the fused stages' own width, so channel compensation (the paper's 128 -> 384)
changes nothing here: `model.channel_compensation=False` builds the same network. What is
smaller: one block per stage slot ("ssk;ssk;ssk,attn;ssk,attn" instead of the released two and
four), one residual block in conv1 and conv2, channels (16 / 16 / 32 / 64 / 64 / 64, 64 after
the BEV), capacities.

What is smaller in the data: a 25.6 m square around the sensor, people 3 to 12 m away and 8 to
14 of them in each frame (more labelled humans per step), no buildings, parked cars or trees, a
64 x 1600 LiDAR reaching 25 degrees down (so people close by keep their feet). The ground is flat
and the point range starts 5 cm above it: the ground is 90 % of a frame's points and would be
most of the voxels; kept, its sheet dilates about threefold through the k5 s2 convs and makes
the step several times slower (docs/design.md, Voxelization). About 1,500 voxels a frame remain,
three quarters of them on people. Augmentation keeps the scene flips, rotation and scaling and
the per-object rotation and scaling; frustum dropout, inter-object noise and point jitter are off,
as they slow learning more than they help in 1,500 steps.

    python -m experiments.train --config=experiments/configs/synthetic_demo.py --workdir=runs/demo

Expected (trained on commit a86e491, 2026-12-25: 8 min 26 s on 2 idle CPU cores, data generation
included; docs/results/learning_runs/demo_a86e491): MPJPE/ALL 0.2230 against the true-heading
baseline's 0.1373, recall 0.9870, 192 false positives, OKS AP 0.0004, headings within 30 degrees
16 % (reversed 17 %): it finds the people but not which way they face (docs/results/learning.md).
"""

from experiments.configs import default


def get_config():
    config = default.get_config()
    config.data.point_range = (-12.8, -12.8, 0.05, 12.8, 12.8, 3.25)  # sparse shape (33, 256, 256)
    config.data.max_voxels = 2_400          # a frame has 1,200 to 2,000
    model = config.model
    model.stem_channels = model.conv2_channels = 16
    model.stem_blocks = 1
    model.block_layout = "ssk;ssk;ssk,attn;ssk,attn"
    model.stage_channels = (32, 64, 64, 64)
    model.compensated_channels = model.neck_channels = model.head_channels = 64
    # Rows per frame; active on a training batch: conv2 about 2,000, conv3 1,200, conv4 390,
    # conv5 160, conv6 64, head grid 450. Tight capacities matter here: a strided conv sorts 27
    # candidate sites per input row, padding included.
    model.capacities = dict(conv2=3_000, conv3=1_700, conv4=600, conv5=256, conv6=128, bev=700,
                            neck=700)
    synthetic = config.input.synthetic
    synthetic.num_humans = (8, 14)
    synthetic.human_distance = (3.0, 12.0)
    synthetic.max_slope = 0.0
    synthetic.curbs = synthetic.buildings = synthetic.vehicles = synthetic.vegetation = False
    lidar = synthetic.lidar
    lidar.num_beams, lidar.num_azimuths = 64, 1600
    lidar.min_inclination_deg = -25.0
    lidar.max_range = 18.2                   # the square's corners
    config.input.data_dir = "data/synthetic_demo"
    config.input.train_frames, config.input.val_frames = 1000, 50   # 0.07 s a frame to make
    config.input.generator_workers = 2
    config.input.point_capacity = 8_000     # in range: 4k to 6k points a frame
    config.input.augment.update(frustum_dropout_prob=0.0, inter_object_noise_prob=0.0,
                                jitter_prob=0.0)
    config.train.num_steps = 1_500
    config.train.log_every = 50
    config.train.checkpoint_every = 500
    config.eval.every = 500
    # A 32 x 32 head grid holding up to 14 humans.
    config.decode.update(top_k=128, nms_pre=128, nms_post=64, max_humans=64)
    # One detection where neighbouring rows decode the same human (docs/design.md, Decoding):
    # 659 false positives -> 164 on this config's checkpoint, recall 0.991 -> 0.987.
    config.decode.peak_filter = True
    return config
