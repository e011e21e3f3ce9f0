"""A VoxelKP that trains on 2 CPU cores: 25.6 m range at the paper's 0.1 m voxels (so the same 0.8 m
head cells), a quarter of the channels, capacities for a procedural frame of that range."""

from experiments.configs import default


def get_config():
    config = default.get_config()
    config.data.point_range = (-25.6, -25.6, -2.0, 25.6, 25.6, 4.0)  # sparse shape (61, 512, 512)
    # The procedural frame holds 40k voxels in this range; augmented training frames up to 53k
    # (the scene rotation brings points from beyond the square's sides into it).
    config.data.max_voxels = 64_000
    model = config.model
    model.stem_channels = 16
    model.conv2_channels = 16
    model.stage_channels = (32, 64, 64, 64)
    model.compensated_channels = 96
    model.neck_channels = 96
    model.head_channels = 64
    # Rows per frame. Active rows on a procedural frame: conv2 73k, conv3 36k, conv4 7.8k,
    # conv5 1.8k, conv6 380, neck 3k; about 25 % headroom. An augmented training batch
    # overflowed conv2 = 90k by 2.9k rows (experiments.bench_train), so conv2 and conv3 have more;
    # one overflowed conv4 = 10k by 1k rows a frame in a 10-step run, so conv4 has 14k.
    model.capacities = dict(conv2=110_000, conv3=55_000, conv4=14_000, conv5=2_500, conv6=600,
                            bev=3_500, neck=4_500)
    # Procedural splits for this range: people within 25 m, the sensor's returns within the
    # square's corners.
    config.input.data_dir = "data/synthetic_demo"
    config.input.train_frames, config.input.val_frames = 400, 50  # 2.5 s a frame to make
    config.input.synthetic.human_distance = (3.0, 25.0)
    config.input.synthetic.lidar.max_range = 37.0
    config.input.point_capacity = 160_000  # 135k to 145k points a frame
    config.input.generator_workers = 2
    config.train.num_steps = 2_000
    config.train.log_every = 10
    config.train.checkpoint_every = 250
    config.eval.every = 500
    # A 64 x 64 head grid holding a few dozen humans: fewer candidates than Waymo's 150 m range.
    config.decode.update(top_k=128, nms_pre=128, nms_post=64, max_humans=64)
    return config
