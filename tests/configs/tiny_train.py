"""A run small enough to train, kill and resume inside a test on 2 CPU cores: 12.8 m of range,
4 to 8 channels, no SSK, attention or hybrid branch, a sparse 32-beam LiDAR, a few frames."""

from experiments.configs import default


def get_config():
    config = default.get_config()
    config.data.point_range = (-6.4, -6.4, -2.0, 6.4, 6.4, 4.0)
    config.data.max_voxels = 3_000
    model = config.model
    model.stem_channels = model.conv2_channels = 4
    model.stem_blocks = 1
    model.stage_channels = (8, 8, 8, 8)
    model.compensated_channels = model.neck_channels = model.head_channels = 8
    model.ssk, model.attention, model.hybrid = False, "none", False
    model.capacities = dict(conv2=3_000, conv3=1_500, conv4=600, conv5=300, conv6=150, bev=300,
                            neck=400)
    synthetic = config.input.synthetic
    synthetic.num_humans = (2, 4)
    synthetic.human_distance = (2.0, 6.0)
    synthetic.buildings = synthetic.vehicles = synthetic.poles = synthetic.vegetation = False
    synthetic.lidar.num_beams, synthetic.lidar.num_azimuths = 32, 600
    synthetic.lidar.max_range = 10.0
    config.input.train_frames, config.input.val_frames = 8, 2
    config.input.point_capacity, config.input.max_objects = 6_000, 8
    config.train.num_steps = 6
    config.train.batch_size = 2
    config.train.log_every = 1
    config.train.checkpoint_every = 2
    config.eval.every = 0
    config.decode.top_k, config.decode.nms_pre = 64, 64
    config.decode.nms_post = config.decode.max_humans = 16
    return config
