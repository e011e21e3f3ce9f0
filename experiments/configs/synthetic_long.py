"""The demo's network and data trained longer, with the levers of docs/results/learning.md: a
learning-curve config for the question the demo's 1,500 steps cannot answer (does the network learn
which way people face, and from which step?). The three levers below are what the measured run
used; on a 4,500-step schedule two seeds each did better without them (learning.md, section 5),
so the next 12,000-step measurement drops them.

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
- 12,000 steps (`train.num_steps`; the one-cycle schedule spans exactly these), validation every
  1,500: about 70 minutes on 2 idle CPU cores at the demo's 3 steps/s.
- `decode.peak_filter = True`: the released max-pool head's filter on decoded centres
  (docs/design.md, Decoding), which leaves one detection where neighbouring rows decode the same
  human: on this config's checkpoint it cuts the false positives from 433 to 73 at a recall of
  0.993 (0.996 without), and PEM/ALL from 0.192 to 0.159.

Expected (docs/results/learning.md, section 4; trained on commit 7ccb26c, 2026-12-18, 1 h 55 min
on 2 cores shared with other jobs, and scored again with the peak filter by this command on the
finished run, commit 0bb4663): MPJPE/ALL 0.1232 against the true-heading baseline's 0.1373
(0.90 x), PEM/ALL 0.1588 (baseline 0.1603), OKS AP 0.4115 (baseline 0.3296), recall 0.9926, 73
false positives; 92.1 % of the matched humans' headings within 30 degrees of the truth (1.3 %
reversed). It passes the baseline from step 9,000.
"""

from experiments.configs import synthetic_demo


def get_config():
    config = synthetic_demo.get_config()
    config.model.direction_classifier = True
    config.data.point_features = "voxel_offsets"
    config.train.peak_learning_rate = 0.001
    config.train.num_steps = 12_000
    config.train.checkpoint_every = 1_500
    config.eval.every = 1_500
    config.decode.peak_filter = True
    return config
