"""Validation during and after training: the model in eval mode on the held-out split, decoded
and scored with the official keypoint metrics (docs/design.md, Decoding and Metrics).

Ground truth is each validation frame as stored (its human boxes, `evaluation.ground_truth_poses`);
the model sees the frame as training does, with the points of unlabelled boxes removed.
"""

from __future__ import annotations

import sys
from typing import Any

import jax
import ml_collections
from tqdm import tqdm

from voxelkp_jax.data.batch import Batcher
from voxelkp_jax.data.frame import Dataset
from voxelkp_jax.data.pipeline import InputIterator
from voxelkp_jax.data.transforms import filters
from voxelkp_jax.evaluation import detections_to_prediction, keypoint_metrics, score_frames
from voxelkp_jax.keypoints import PART_GROUPS
from voxelkp_jax.metrics import FramePrediction
from voxelkp_jax.model.predictions import HeadGrid
from voxelkp_jax.model.voxelkp import build_model
from voxelkp_jax.predictor import detect


def _without_unlabelled_points(frame, rng):
    return filters.remove_points_in_unlabelled_boxes(frame)


class Validator:
    """Scores a train state on the first `config.eval.frames` validation frames (0: all).

    Validation batches hold `train.batch_size` frames (fewer if the split is smaller); frames
    beyond the last whole batch are left out and counted in the result ("frames_left_out").
    """

    def __init__(self, config: ml_collections.ConfigDict, grid: HeadGrid, source: Dataset,
                 batcher: Batcher):
        keypoint_metrics(config.eval)  # bad settings fail now, not after the training
        wanted = config.eval.frames or len(source)
        count = min(wanted, len(source))
        self.batch_size = min(config.train.batch_size, count)
        self.frames = count - count % self.batch_size
        self.frames_left_out = count - self.frames
        self.config, self.source, self.batcher = config, source, batcher
        model = build_model(config.model, batch_size=self.batch_size)
        self._detect = jax.jit(lambda variables, batch: detect(
            model, grid, config.decode, variables, batch.sparse_voxels())[0])

    def batches(self) -> InputIterator:
        return InputIterator(self.source, self.batcher, batch_size=self.batch_size, seed=0,
                             transform=_without_unlabelled_points, indices=range(self.frames),
                             shuffle=False, num_epochs=1, prefetch=self.config.input.prefetch,
                             frame_workers=self.config.input.frame_workers)

    def predictions(self, variables) -> dict[str, FramePrediction]:
        """{frame id: the model's prediction} for the scored frames, given {"params",
        "batch_stats"}."""
        predictions = {}
        with self.batches() as batches:
            bar = tqdm(batches, total=self.frames // self.batch_size, unit="batch",
                       desc="validating", file=sys.stderr, leave=False)
            for batch in bar:
                detections = jax.device_get(self._detect(variables, batch))
                for sample, index in enumerate(batch.frame_index):
                    frame_id = self.source.frame_ids[int(index)]
                    predictions[frame_id] = detections_to_prediction(detections, sample, frame_id)
        return predictions

    def __call__(self, state: Any) -> dict:
        """{"frames", "frames_left_out", "frames_without_predictions", "metrics"} for a train
        state with `params` and `batch_stats` (one copy, as `TrainDriver.host_state` gives)."""
        variables = jax.tree.map(lambda x: x.addressable_data(0),
                                 {"params": state.params, "batch_stats": state.batch_stats})
        predictions = self.predictions(variables)
        result = score_frames((self.source[i] for i in range(self.frames)),
                              lambda frame: predictions[frame.frame_id],
                              keypoint_metrics(self.config.eval))
        return {"frames_left_out": self.frames_left_out, **result}


def logged_values(metrics: dict) -> dict[str, float]:
    """The numbers of a `KeypointMetrics.result()` that go to the metrics log: MPJPE, PEM and OKS
    AP per part group and the match counts."""
    names = [f"{metric}/{part}" for part in PART_GROUPS for metric in ("MPJPE", "PEM")]
    names += [f"OKS/{part} AP" for part in PART_GROUPS]
    names += [k for k in metrics if k.startswith("COUNT/")]
    return {name: float(metrics[name]) for name in names}
