"""The authors' released VoxelKP (kp_effv2next4_voxelnext_iou_aug_bev_channel.yaml) on Waymo: the
paper's config with the model settings the release differs in (`default.RELEASED_MODEL`).

`python -m experiments.import_released` writes a run folder with this config and the converted
checkpoint (docs/using.md, "The authors' checkpoint").
"""

from experiments.configs import default


def get_config():
    config = default.get_config()
    config.model.update(default.RELEASED_MODEL)
    return config
