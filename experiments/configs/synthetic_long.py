"""The demo's network and data trained longer, with the levers of docs/results/learning.md: a
learning-curve config for the question the demo's 1,500 steps cannot answer (does the network learn
which way people face, and from which step?).

    python -m experiments.train --config=experiments/configs/synthetic_long.py --workdir=runs/long

What differs from `synthetic_demo.py`, and why (docs/results/learning.md):
- `model.direction_classifier`: SECOND's 2-bin classifier of the heading's half turn (loss weight
  0.2), a cross-entropy signal for front against back that the (cos, sin) L1 lacks where the
  output hedges; decoding picks the half turn from it.
- `data.point_features = "voxel_offsets"`: the x and y channels hold the points' offset from their
  voxel's centre instead of absolute coordinates (+-12.8 m here), so the same local shape gives the
  same features wherever it stands.
- `train.peak_learning_rate = 0.001`: the released 0.003 was set for 16 frames a step; on the crop
  task (`experiments.crop_task`) 0.003 learns front from back far more slowly than 0.001.
- 24,000 steps (`train.num_steps`; the one-cycle schedule spans exactly these), validation every
  1,500: about 2 h 15 min on 2 idle CPU cores at the demo's 3 steps/s (not yet run to the end).

Measured (docs/results/learning.md, section 4): cut to a 6,000-step schedule
(`--config.train.num_steps=6000`), the network learns the front between steps 1,500 and 3,000; at
step 4,500, 79 % of the matched humans' headings lie within 30 degrees of the truth (1.3 %
reversed) and MPJPE/ALL is 0.1527 against the true-heading baseline's 0.1373.
"""

from experiments.configs import synthetic_demo


def get_config():
    config = synthetic_demo.get_config()
    config.model.direction_classifier = True
    config.data.point_features = "voxel_offsets"
    config.train.peak_learning_rate = 0.001
    config.train.num_steps = 24_000
    config.train.checkpoint_every = 1_500
    config.eval.every = 1_500
    return config
