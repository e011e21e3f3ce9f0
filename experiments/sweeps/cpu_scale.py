"""The paper's ablation tables at a scale that trains on 2 CPU cores: the demo config's model and
data, a quarter of its training steps, validated once at the end.

Sizing: the three tables hold 10 distinct runs when they share one --workdir (the full model is
the same run in all three). Each run compiles its own model (about 2 minutes on 2 cores) and
validates once (about 1 minute); a quarter of the demo's ~10 minutes of training adds about 2.5,
so about 5.5 minutes a run and an hour for the three tables (estimated from the demo's budget, not
measured; the variants without SSK or attention step faster, naive3d slower).
"""

from experiments.configs import synthetic_demo

BASE = "experiments/configs/synthetic_demo.py"
_DEMO_STEPS = synthetic_demo.get_config().train.num_steps
NUM_STEPS = max(1, _DEMO_STEPS // 4)
OVERRIDES = {
    "train.num_steps": NUM_STEPS,
    "train.checkpoint_every": max(1, NUM_STEPS // 5),  # a killed sweep loses a fifth of a run
    "eval.every": 0,                                    # validate only at the end
}


def on_cpu(sweep: dict) -> dict:
    """A paper-scale sweep moved onto the demo config with the settings above."""
    return {**sweep, "base": BASE, "overrides": {**sweep.get("overrides", {}), **OVERRIDES},
            "caption": f"{sweep['caption']} CPU scale: {BASE} for {NUM_STEPS} steps."}
