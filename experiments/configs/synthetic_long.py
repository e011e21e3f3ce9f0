"""The demo's network and data trained longer: a learning-curve config for the question the
demo's 1,500 steps cannot answer (does the network learn which way people face, and from which
step?).

    python -m experiments.train --config=experiments/configs/synthetic_long.py --workdir=runs/long

What differs from `synthetic_demo.py`, and why (docs/results/learning.md):
- 12,000 steps (`train.num_steps`; the one-cycle schedule spans exactly these), validation and a
  checkpoint every 1,500: about 70 minutes on 2 idle CPU cores at the demo's 3 steps/s.
- `decode.peak_filter = True`: the released max-pool head's filter on decoded centres
  (docs/design.md, Decoding), which leaves one detection where neighbouring rows decode the same
  human.
The recipe is the demo's, the released one: absolute point features, no direction classifier,
peak learning rate 0.003. The three levers an earlier version of this config carried (a
direction classifier, voxel-offset point features, peak rate 0.001) did worse on both seeds of a
4,500-step schedule and on a 12,000-step run (learning.md, sections 4 and 5).

Expected (trained on commit 5b1039b, 2026-12-24, 1 h 40 min on 2 cores shared with test runs
for about 40 minutes of it; docs/results/learning_runs/long12k_nolevers): MPJPE/ALL 0.1193
against the true-heading baseline's 0.1373 (0.87 x), PEM/ALL 0.1493 (baseline 0.1603), OKS AP
0.4437 (baseline 0.3296), recall 0.9944, 48 false positives; 93.6 % of the matched humans'
headings within 30 degrees of the truth (0.6 % reversed). It passes the baseline from step 7,500
(0.1387 there, 1.01 x; 0.1281 at step 9,000). The other seed (`--config.train.seed=1`,
commit 6d63195, 2026-12-25, 57 min on 2 cores; docs/results/learning_runs/long12k_s1):
MPJPE/ALL 0.1197 (0.87 x), PEM/ALL 0.1532, OKS AP 0.4457, 55 false positives, 91.8 % of
headings within 30 degrees (learning.md, section 19). With `--config.train.num_steps=24000` (about
2 h 20 min idle; docs/results/learning_runs/long24k): MPJPE/ALL 0.1048 (0.76 x), PEM/ALL 0.1375,
OKS AP 0.5255, 33 false positives, 95.5 % of headings within 30 degrees (learning.md, section 9).
"""

from experiments.configs import synthetic_demo


def get_config():
    config = synthetic_demo.get_config()
    config.train.num_steps = 12_000
    config.train.checkpoint_every = 1_500
    config.eval.every = 1_500
    config.decode.peak_filter = True
    return config
