"""The paper's attention ablation: the full model without attention, with stratified attention
(a dense local window plus a pooled wider one) and with box attention (docs/design.md,
Ablations)."""

from experiments.sweep_file import paper_row
from experiments.sweeps.paper_components import BASE, SWITCHES, VOXELKP


def get_sweep():
    return dict(
        base=BASE,
        caption="Different self-attention methods (none: no attention blocks).",
        columns=SWITCHES,
        runs={
            "no_attention": {"model.attention": "none"},
            "stratified": {"model.attention": "stratified"},
            "voxelkp": {},
        },
        paper={
            "no_attention": paper_row(mpjpe=(0.0659, 0.0956, 0.1405, 0.1855, 0.0831, 0.1077,
                                             0.1515, 0.1181)),
            "stratified": paper_row(mpjpe=(0.0650, 0.0911, 0.1347, 0.1995, 0.0819, 0.1245,
                                           0.1919, 0.1266)),
            "voxelkp": VOXELKP,
        },
    )
