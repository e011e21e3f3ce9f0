"""The paper's ablation tables at a scale that trains on 2 CPU cores: the demo config's model and
data, a quarter of its training steps, validated once at the end.

Sizing, measured: the three tables hold 11 distinct runs when they share one --workdir (the full
model is the same run in all three; the component table adds a second seed of it). On 2 idle
cores they took 48 minutes in all, 2.5 to 7 minutes a run: compiling, 375 steps, one validation
(README, Ablation sweeps).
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
