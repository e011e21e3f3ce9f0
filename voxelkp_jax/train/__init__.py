"""Training: the optimizer, the train state, the train step and its multi-device drivers."""
