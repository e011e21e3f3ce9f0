"""The paper's component ablation (its "Overall ablation" table): from the VoxelNeXt baseline,
add the spatially aware BEV, SSK, box attention and the hybrid MLP branch one at a time
(docs/design.md, Ablations)."""

from experiments.sweep_file import paper_row

BASE = "experiments/configs/voxelkp_waymo.py"
# The full model's row, shared by the three tables (all measured on the same final model).
VOXELKP = paper_row(mpjpe=(0.0570, 0.0669, 0.0948, 0.1467, 0.0670, 0.0820, 0.1084, 0.0887),
                    pem=0.1695, oks_ap=0.7300)
SWITCHES = {"model.bev": "BEV", "model.ssk": "SSK", "model.attention": "attention",
            "model.hybrid": "hybrid", "model.channel_compensation": "cp."}


def get_sweep():
    plain = {"model.ssk": False, "model.attention": "none", "model.hybrid": False}
    return dict(
        base=BASE,
        caption="Overall ablation for the effectiveness of each component.",
        columns=SWITCHES,
        runs={
            # experiments/configs/voxelnext_baseline.py's switches
            "voxelnext": {**plain, "model.bev": "voxelnext"},
            "spatial_bev": plain,
            "ssk": {"model.attention": "none", "model.hybrid": False},
            "box_attention": {"model.hybrid": False},
            "voxelkp": {},
        },
        paper={
            "voxelnext": paper_row(mpjpe=(0.0631, 0.1486, 0.2313, 0.2395, 0.1142, 0.1431, 0.1932,
                                          0.1612), pem=0.2350),
            "spatial_bev": paper_row(mpjpe=(0.0721, 0.0995, 0.1456, 0.1904, 0.0870, 0.1277,
                                            0.1928, 0.1304), pem=0.2069),
            "ssk": paper_row(mpjpe=(0.0603, 0.0848, 0.1232, 0.1715, 0.0759, 0.1084, 0.1608,
                                    0.1118), pem=0.1889),
            "box_attention": paper_row(mpjpe=(0.0558, 0.0604, 0.0903, 0.1679, 0.0620, 0.1091,
                                              0.1834, 0.1039), pem=0.1791),
            "voxelkp": VOXELKP,
        },
    )
