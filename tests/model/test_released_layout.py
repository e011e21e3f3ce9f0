"""The released layout (experiments/configs/voxelkp_released.py) has the release's parameters:
the counts the authors' modules give (tests/fixtures/released_state_dict.json) and, per variable,
the shape the mapping fills from the released key (voxelkp_jax.model.released_weights); and the
conversion's refusals, each naming the key."""

import math
import re

import jax
import numpy as np
import pytest

from experiments.configs import default
from support.released_model import fixture, model_shapes
from voxelkp_jax.model import released_weights

HEADS = "heads"


def count(tree) -> int:
    return sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(tree))


@pytest.fixture(scope="module")
def released():
    return model_shapes()


def test_released_layout_has_the_release_parameter_count(released):
    # Trainable parameters only: batch statistics are "batch_stats", torch's buffers.
    params = released["params"]
    backbone = {k: v for k, v in params.items() if k != HEADS}
    assert count(params) == 111_111_202 == fixture()["trainable"]["total"]
    assert count(backbone) == 100_459_744 == fixture()["trainable"]["backbone_3d"]
    assert count(params[HEADS]) == 10_651_458 == fixture()["trainable"]["dense_head"]


def test_paper_layout_keeps_the_paper_squeeze():
    # C/4 in the SSK squeeze, no biases before BN: 153,536 more than the release.
    assert count(model_shapes(default.get_config())["params"]) == 111_264_738


def test_every_mapped_variable_has_the_shape_of_its_released_key(released):
    shapes = {k: tuple(v["shape"]) for k, v in fixture()["state_dict"].items()}
    wanted = {(c, *path): leaf.shape for c in ("params", "batch_stats")
              for path, leaf in released_weights._flat(released[c]).items()}
    entries = released_weights.mapping()
    assert sorted((e.collection, *e.path) for e in entries) == sorted(wanted)
    for entry in entries:
        built = entry.build([np.zeros(shapes[k], np.float32) for k in entry.sources])
        assert built.shape == wanted[(entry.collection, *entry.path)], entry


def test_every_released_key_is_mapped_once_or_unused_for_a_reason():
    sources = [k for e in released_weights.mapping() for k in e.sources]
    assert len(sources) == len(set(sources))
    unmapped = set(fixture()["state_dict"]) - set(sources)
    assert unmapped and all(released_weights.unused_reason(k) for k in unmapped)
    assert {k.rsplit(".", 1)[-1] for k in unmapped} == {"global_step", "num_batches_tracked"}


def zero_state_dict() -> dict[str, np.ndarray]:
    """The fixture's keys at their shapes, all zeros (allocated lazily)."""
    return {k: np.zeros(v["shape"], np.float32 if v["dtype"] == "float32" else np.int64)
            for k, v in fixture()["state_dict"].items()}


def test_convert_names_the_key_that_is_foreign_missing_or_mis_shaped_and_what_is_unfilled(
        released):
    state = zero_state_dict()
    first = released_weights.mapping()[0].sources[0]
    grown = (state[first].shape[0] + 1, *state[first].shape[1:])
    cases = (({**state, "backbone_3d.extra.weight": np.zeros(3)},
              "the checkpoint's backbone_3d.extra.weight (3,) maps to no variable"),
             ({k: v for k, v in state.items() if k != first}, f"the checkpoint lacks {first} "),
             ({**state, first: np.zeros(grown, np.float32)},
              f"the checkpoint's {first} {grown} does not fit "))
    for state_dict, message in cases:
        with pytest.raises(ValueError, match=re.escape(message)):
            released_weights.convert(state_dict, released)
    # a variable of the model that no released key fills
    extra = {**released, "params": {**released["params"],
                                    "extra": {"kernel": jax.ShapeDtypeStruct((1,), np.float32)}}}
    with pytest.raises(ValueError, match="no released key fills params/extra/kernel "):
        released_weights.convert(state, extra)
