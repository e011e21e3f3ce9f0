"""Does the long recipe need its levers? `synthetic_long.py` with and without them, two seeds each,
on a 4,500-step schedule (docs/results/learning.md, section 5).

    python -m experiments.sweep --sweep=experiments/sweeps/cpu_long_levers.py --workdir=runs/levers

The levers are the three settings `synthetic_long.py` carried when this sweep ran: the direction
classifier, point features relative to the voxel, and the peak learning rate 0.001 (instead of the
released 0.003); the config dropped them on this sweep's result. "no_levers" is the demo config on
the same schedule. Each run is about 25 minutes on 2 idle CPU cores; the sweep trains them one
after the other.
"""

BASE = "experiments/configs/synthetic_long.py"
NUM_STEPS = 4_500
LEVERS = {"model.direction_classifier": True, "data.point_features": "voxel_offsets",
          "train.peak_learning_rate": 0.001}


def get_sweep():
    return {
        "base": BASE,
        "caption": f"The long recipe's levers, {NUM_STEPS} steps, two seeds each.",
        # decoded without the peak filter, as these runs were scored before the synthetic
        # configs took it up (docs/results/learning.md, section 5)
        "overrides": {"train.num_steps": NUM_STEPS, "train.checkpoint_every": 1_500,
                      "eval.every": 1_500, "decode.peak_filter": False},
        "runs": {"levers": LEVERS, "levers_seed1": {**LEVERS, "train.seed": 1},
                 "no_levers": {}, "no_levers_seed1": {"train.seed": 1}},
        "columns": {"model.direction_classifier": "dir. classifier",
                    "data.point_features": "point features",
                    "train.peak_learning_rate": "peak rate"},
    }
