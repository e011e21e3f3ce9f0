"""Evaluation: a trained network's humans, and the mean-pose baseline's, scored with the official
keypoint metrics (`voxelkp_jax.metrics`, NumPy only), one way for every caller.

`scoring`: frame records and predictions to the metrics (`score_frames`, the one loop), the scores
files and tables (`write_scores`). `predictor`: a trained model as one jitted function of a point
cloud (`Predictor`, and `detect`, its network-and-decode half). `baseline`: the mean pose placed in
the true boxes. `validation`: the model on the validation split in batches from the input pipeline,
as the trainer scores it (`Validator`).

Import the modules by name (`from voxelkp_jax.evaluation.scoring import score_frames`); `scoring`
and `baseline` import no JAX.
"""
