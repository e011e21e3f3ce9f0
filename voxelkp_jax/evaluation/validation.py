"""Validation during and after training: the model in eval mode on the held-out split, decoded
and scored with the official keypoint metrics (docs/design.md, Decoding and Metrics).

Ground truth is each validation frame as stored (its human boxes, `scoring.ground_truth_poses`);
the model sees the frame as training does, with the points of unlabelled boxes removed.
"""

from __future__ import annotations

import functools
import os
import sys
import threading
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
from tqdm import tqdm

from voxelkp_jax.atomic import atomic_folder
from voxelkp_jax.data.batch import Batcher
from voxelkp_jax.data.frame import Dataset
from voxelkp_jax.data.pipeline import InputIterator
from voxelkp_jax.data.transforms import filters
from voxelkp_jax.evaluation.baseline import mean_pose_prediction
from voxelkp_jax.evaluation.predictor import detect
from voxelkp_jax.evaluation.scoring import (
    detections_to_prediction,
    keypoint_metrics,
    score_frames,
)
from voxelkp_jax.keypoints import PART_GROUPS
from voxelkp_jax.metrics import FramePrediction, PredictionFolder
from voxelkp_jax.model.grid import HeadGrid
from voxelkp_jax.model.voxelkp import build_model


def _without_unlabelled_points(frame, rng):
    return filters.remove_points_in_unlabelled_boxes(frame)


def _variables(state: Any) -> dict:
    return jax.tree.map(lambda x: x.addressable_data(0),
                        {"params": state.params, "batch_stats": state.batch_stats})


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

    def compile_in_background(self, state: Any) -> threading.Thread:
        """Starts compiling the detection program in a thread (what the first `__call__` would
        do), so that it compiles while training compiles its step; join the thread before
        calling. The thread reads a copy of `state`'s variables, so a step may donate `state`."""
        variables = jax.tree.map(jnp.copy, _variables(state))
        batch = self.batches().make_batch(0, 0)
        thread = threading.Thread(
            target=lambda: jax.block_until_ready(self._detect(variables, batch)), daemon=True)
        thread.start()
        return thread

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

    def __call__(self, state: Any, prediction_dir: str | os.PathLike | None = None) -> dict:
        """{"frames", "frames_left_out", "frames_without_predictions", "metrics"} for a train
        state with `params` and `batch_stats` (one copy, as `TrainDriver.host_state` gives).
        With `prediction_dir`, each frame's predictions are also written there as a prediction
        file (`voxelkp_jax.metrics.PredictionFolder`); the folder appears whole, replacing an
        earlier one only when complete (`voxelkp_jax.atomic.atomic_folder`)."""
        predictions = self.predictions(_variables(state))
        if prediction_dir is not None:
            with atomic_folder(prediction_dir) as folder:
                writer = PredictionFolder(folder)
                for prediction in predictions.values():
                    writer.write(prediction)
        return self._score(lambda frame: predictions[frame.frame_id])

    def baseline(self, mean_pose) -> dict:
        """The mean-pose baseline (`evaluation.baseline`, `mean_pose` [14, 3] in box units) on
        the same frames, scored the same way as `__call__`."""
        return self._score(functools.partial(mean_pose_prediction, mean_pose=mean_pose))

    def _score(self, predict) -> dict:
        """`score_frames` of the scored frames with `predict(frame) -> FramePrediction`."""
        result = score_frames((self.source[i] for i in range(self.frames)), predict,
                              keypoint_metrics(self.config.eval))
        return {"frames_left_out": self.frames_left_out, **result}


def logged_values(metrics: dict) -> dict[str, float]:
    """The numbers of a `KeypointMetrics.result()` that go to the metrics log: MPJPE, PEM and OKS
    AP per part group, the heading shares and the match counts."""
    names = [f"{metric}/{part}" for part in PART_GROUPS for metric in ("MPJPE", "PEM")]
    names += [f"OKS/{part} AP" for part in PART_GROUPS]
    names += [k for k in metrics if k.startswith(("HEADING/", "COUNT/"))]
    return {name: float(metrics[name]) for name in names}
