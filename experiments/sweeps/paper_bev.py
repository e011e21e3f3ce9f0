"""The paper's BEV ablation: the full model with a naive 3D head tensor instead of a BEV, with
the spatially aware BEV without channel compensation, and as published; plus the VoxelNeXt BEV on
the full model, which the paper does not report (docs/design.md, Ablations)."""

from experiments.configs import voxelkp_waymo
from experiments.sweep_file import paper_row
from experiments.sweeps.paper_components import BASE, SWITCHES, VOXELKP


def naive3d(capacities) -> dict:
    """The naive 3D run for a model with these `capacities`: its fused tensor stays 3D, so it
    gets room for every conv4..conv6 row, and the neck's dilating conv grows it in z as well as
    in y and x (3 times the fused rows: an allowance, not a measurement; overflow is counted and
    reported by the trainer)."""
    fused = capacities.conv4 + capacities.conv5 + capacities.conv6
    return {"model.bev": "naive3d", "model.capacities.bev": fused,
            "model.capacities.neck": 3 * fused}


def bev_sweep(capacities) -> dict:
    """The table for a base config whose model has these `capacities`."""
    return dict(
        base=BASE,
        caption="Ablation study for the spatially aware BEV module (cp.: channel compensation).",
        columns={**SWITCHES, "model.capacities.bev": "bev rows",
                 "model.capacities.neck": "neck rows"},
        runs={
            "naive3d": naive3d(capacities),
            "voxelnext_bev": {"model.bev": "voxelnext"},
            "no_compensation": {"model.channel_compensation": False},
            "voxelkp": {},
        },
        paper={
            "naive3d": paper_row(mpjpe=(2.4620, 2.4559, 2.4492, 2.4449, 2.4394, 2.4264, 2.419,
                                        2.4422)),
            "no_compensation": paper_row(mpjpe=(0.0688, 0.0714, 0.0982, 0.1657, 0.0723, 0.1029,
                                                0.1595, 0.1053)),
            "voxelkp": VOXELKP,
        },
    )


def get_sweep():
    return bev_sweep(voxelkp_waymo.get_config().model.capacities)
