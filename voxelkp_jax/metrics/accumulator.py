"""`KeypointMetrics`: official Waymo keypoint metrics accumulated over frames, per part group.

Per frame: match (official mean-error matcher or 3D-box-IoU Hungarian), pair (`pair_objects`), then
add up the terms. At the end every metric is a micro average over all keypoints (MPJPE, PEM, PCK) or
objects (OKS) of all frames. Keys follow upstream's naming: `MPJPE/ALL`, `PEM/HEAD`, `OKS/ALL AP`,
`OKS/ALL P @ 0.50`, `PCK/ALL @ 0.20` (PCK thresholds are absolute, in metres), plus `COUNT/...` keys
and `MATCHER`, the name of the matcher that produced them. Beside the official metrics, the heading
of the matched boxes: `HEADING/WITHIN 30` and `HEADING/REVERSED 30`, the shares of matched humans
whose predicted box heading lies within 30 degrees of the true heading and of its reverse (a model
that has the body's axis but not its front scores about the same on both), and `HEADING/FRONT`,
the share whose heading is less than 90 degrees off (front told from back; a coin toss gives 0.5).

Two deliberate departures from upstream's Keras means, both documented in the README: an empty
denominator gives NaN, not 0; and "AP" is the mean over thresholds of the precisions over all
objects, where upstream averages per `update_state` call (the same when all objects arrive in one
call).
"""

from collections.abc import Mapping, Sequence

import numpy as np

from voxelkp_jax import keypoints as keypoint_defaults
from voxelkp_jax.boxes import wrap_angle
from voxelkp_jax.metrics.keypoints import (
    DEFAULT_OKS_THRESHOLDS,
    DEFAULT_PCK_THRESHOLDS,
    PEM_PENALTY,
    mpjpe_terms,
    object_keypoint_similarity,
    oks_above,
    pck_terms,
    pem_terms,
)
from voxelkp_jax.metrics.matching import MATCHERS, PairedPoses, Poses, match, pair_objects

HEADING_TOLERANCE = np.deg2rad(30.0)


def heading_error(predicted: np.ndarray, true: np.ndarray) -> np.ndarray:
    """|predicted - true| wrapped to [0, pi] radians, element-wise."""
    return np.abs(wrap_angle(np.asarray(predicted) - np.asarray(true)))


class KeypointMetrics:
    """Accumulates keypoint metrics over frames: `update(gt, pr)` per frame, `result()` at the end.

    Args:
      matcher: "mean_error" (official, default; what PEM is defined with) or "box_iou" (3D IoU >=
        `iou_threshold`, Hungarian: the VoxelKP paper's protocol for MPJPE and OKS).
      part_groups: name -> keypoint slots; defaults to the 14 Waymo laser keypoints' groups.
      oks_scales: [K] per-keypoint OKS scales.
      pem_penalty: PEM's C in metres (also the matcher's candidate distance).
      iou_threshold: IoU a box match needs with the "box_iou" matcher.
      oks_thresholds, pck_thresholds: thresholds of the OKS precisions and of PCK (metres).
    """

    def __init__(self, matcher: str = "mean_error",
                 part_groups: Mapping[str, Sequence[int]] = keypoint_defaults.PART_GROUPS,
                 oks_scales=keypoint_defaults.OKS_SCALES, pem_penalty: float = PEM_PENALTY,
                 iou_threshold: float = 0.5, oks_thresholds=DEFAULT_OKS_THRESHOLDS,
                 pck_thresholds=DEFAULT_PCK_THRESHOLDS):
        if matcher not in MATCHERS:
            raise ValueError(f"unknown matcher {matcher!r}; use one of {MATCHERS}")
        self.matcher = matcher
        self.oks_scales = np.asarray(oks_scales, np.float64)
        self.part_groups = {name: np.asarray(slots, np.int64)
                            for name, slots in part_groups.items()}
        for name, slots in self.part_groups.items():
            if slots.size == 0 or slots.min() < 0 or slots.max() >= len(self.oks_scales):
                raise ValueError(f"part group {name!r} {slots.tolist()} must name slots of the "
                                 f"{len(self.oks_scales)} keypoints")
        self.pem_penalty = float(pem_penalty)
        self.iou_threshold = float(iou_threshold)
        self.oks_thresholds = tuple(float(t) for t in oks_thresholds)
        self.pck_thresholds = tuple(float(t) for t in pck_thresholds)
        groups = len(self.part_groups)
        sums = ("mpjpe", "mpjpe_weight", "pem", "pem_weight", "pck_weight", "oks_objects")
        self._sums = {name: np.zeros(groups) for name in sums}
        self._pck_hits = np.zeros((groups, len(self.pck_thresholds)))
        self._oks_above = np.zeros((groups, len(self.oks_thresholds)))
        self._counts = {"FRAMES": 0, "MATCHED": 0, "FALSE_NEGATIVES": 0, "FALSE_POSITIVES": 0}
        self._headings = {"WITHIN 30": 0, "REVERSED 30": 0, "FRONT": 0}

    @property
    def num_keypoints(self) -> int:
        return len(self.oks_scales)

    def update(self, gt: Poses, pr: Poses) -> PairedPoses:
        """Adds one frame; returns its paired objects (matches, false negatives, false positives).

        Args:
          gt: the frame's ground-truth humans (all of them: those without a visible keypoint only
            absorb predictions).
          pr: the frame's predicted humans; `Poses.empty(K)` for a frame without predictions.
        """
        for name, poses in (("ground truth", gt), ("predictions", pr)):
            if len(poses) and poses.num_keypoints != self.num_keypoints:
                raise ValueError(f"{name} have {poses.num_keypoints} keypoints per object, the "
                                 f"metrics were set up for {self.num_keypoints}")
        matching = match(gt, pr, self.matcher, self.pem_penalty, self.iou_threshold)
        pairs = pair_objects(gt, pr, matching)
        self._counts["FRAMES"] += 1
        self._counts["MATCHED"] += pairs.num_matched
        self._counts["FALSE_NEGATIVES"] += pairs.num_false_negatives
        self._counts["FALSE_POSITIVES"] += pairs.num_false_positives
        for g, slots in enumerate(self.part_groups.values()):
            self._add_group(g, slots, pairs)
        matched = slice(0, pairs.num_matched)
        error = heading_error(pairs.pr.boxes[matched, 6], pairs.gt.boxes[matched, 6])
        self._headings["WITHIN 30"] += int(np.sum(error <= HEADING_TOLERANCE))
        self._headings["REVERSED 30"] += int(np.sum(error >= np.pi - HEADING_TOLERANCE))
        self._headings["FRONT"] += int(np.sum(error < np.pi / 2))
        return pairs

    def _add_group(self, g: int, slots: np.ndarray, pairs: PairedPoses) -> None:
        args = (pairs.gt.keypoints[:, slots], pairs.pr.keypoints[:, slots],
                pairs.gt.visibility[:, slots], pairs.pr.visibility[:, slots])
        error, weight = mpjpe_terms(*args)
        self._sums["mpjpe"][g] += np.sum(error * weight)
        self._sums["mpjpe_weight"][g] += np.sum(weight)
        cost, weight = pem_terms(*args, penalty=self.pem_penalty)
        self._sums["pem"][g] += np.sum(cost * weight)
        self._sums["pem_weight"][g] += np.sum(weight)
        hits, weight = pck_terms(*args, thresholds=self.pck_thresholds)
        self._pck_hits[g] += np.sum(hits * weight, axis=(1, 2))
        self._sums["pck_weight"][g] += np.sum(weight)
        # Only rows with real ground truth count as objects for OKS (upstream gives
        # padded boxes weight 0).
        has_gt = pairs.has_gt
        oks = object_keypoint_similarity(*(a[has_gt] for a in args), pairs.gt.boxes[has_gt],
                                         self.oks_scales[slots])
        self._oks_above[g] += oks_above(oks, self.oks_thresholds).sum(axis=1)
        self._sums["oks_objects"][g] += len(oks)

    def result(self) -> dict[str, float | int | str]:
        """All metrics so far, keyed as upstream names them.

        For every part group G: `MPJPE/G`, `PEM/G` (metres), `OKS/G AP`, `OKS/G P @ t`, `PCK/G @ t`;
        then `HEADING/WITHIN 30`, `HEADING/REVERSED 30`, `HEADING/FRONT` (shares of the matched
        humans), `COUNT/FRAMES`, `COUNT/MATCHED`, `COUNT/FALSE_NEGATIVES`, `COUNT/FALSE_POSITIVES`
        and `MATCHER`. A metric with nothing to average is NaN.
        """
        def ratio(numerator, denominator):
            return float(numerator / denominator) if denominator > 0 else float("nan")

        result: dict[str, float | int | str] = {"MATCHER": self.matcher}
        for g, name in enumerate(self.part_groups):
            result[f"MPJPE/{name}"] = ratio(self._sums["mpjpe"][g], self._sums["mpjpe_weight"][g])
            result[f"PEM/{name}"] = ratio(self._sums["pem"][g], self._sums["pem_weight"][g])
            precisions = [ratio(n, self._sums["oks_objects"][g]) for n in self._oks_above[g]]
            for threshold, precision in zip(self.oks_thresholds, precisions, strict=True):
                result[f"OKS/{name} P @ {threshold:.2f}"] = precision
            result[f"OKS/{name} AP"] = float(np.mean(precisions)) if precisions else float("nan")
            for threshold, hits in zip(self.pck_thresholds, self._pck_hits[g], strict=True):
                result[f"PCK/{name} @ {threshold:.2f}"] = ratio(hits, self._sums["pck_weight"][g])
        result.update({f"HEADING/{name}": ratio(count, self._counts["MATCHED"])
                       for name, count in self._headings.items()})
        result.update({f"COUNT/{name}": count for name, count in self._counts.items()})
        return result
