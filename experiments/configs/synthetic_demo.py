"""A VoxelKP that trains on 2 CPU cores: 25.6 m range at the paper's 0.1 m voxels (so the same 0.8 m
head cells), a quarter of the channels, capacities for a procedural frame of that range."""

from experiments.configs import default


def get_config():
    config = default.get_config()
    config.data.point_range = (-25.6, -25.6, -2.0, 25.6, 25.6, 4.0)  # sparse shape (61, 512, 512)
    config.data.max_voxels = 48_000  # the procedural frame holds 40k voxels in this range
    model = config.model
    model.stem_channels = 16
    model.conv2_channels = 16
    model.stage_channels = (32, 64, 64, 64)
    model.compensated_channels = 96
    model.neck_channels = 96
    model.head_channels = 64
    # Rows per frame. Active rows on a procedural frame: conv2 73k, conv3 36k, conv4 7.8k,
    # conv5 1.8k, conv6 380, neck 3k; about 25 % headroom.
    model.capacities = dict(conv2=90_000, conv3=45_000, conv4=10_000, conv5=2_500, conv6=600,
                            bev=3_500, neck=4_500)
    # A 64 x 64 head grid holding a few dozen humans: fewer candidates than Waymo's 150 m range.
    config.decode.update(top_k=128, nms_pre=128, nms_post=64, max_humans=64)
    return config
