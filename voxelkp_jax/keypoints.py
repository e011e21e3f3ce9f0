"""The 14 Waymo laser keypoints: order, type ids, part groups, bones and OKS scales
(docs/design.md, Keypoints).

Plain NumPy constants shared by data, training and metrics. Metric functions take these as defaults
but accept any number of keypoints.
"""

import numpy as np

NAMES = (
    "nose", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist",
    "right_wrist", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
    "right_ankle", "head_center",
)
NUM_KEYPOINTS = len(NAMES)

# Waymo `KeypointType` id of each slot; a label of another type has no slot.
WAYMO_TYPE_IDS = (1, 5, 13, 6, 14, 7, 15, 8, 16, 9, 17, 10, 18, 20)
SLOT_OF_WAYMO_TYPE = {type_id: slot for slot, type_id in enumerate(WAYMO_TYPE_IDS)}

VIS_MISSING, VIS_OCCLUDED, VIS_VISIBLE = 0, 1, 2

# Part groups of every per-part table, in table order; "ALL" is every keypoint.
PART_GROUPS = {
    "HEAD": (0, 13),
    "SHOULDERS": (1, 2),
    "ELBOWS": (3, 4),
    "WRISTS": (5, 6),
    "HIPS": (7, 8),
    "KNEES": (9, 10),
    "ANKLES": (11, 12),
    "ALL": tuple(range(NUM_KEYPOINTS)),
}

# Bones of the skeleton loss and drawings, as (parent, child) slots.
BONES = (
    (0, 13), (1, 3), (2, 4), (3, 5), (4, 6), (7, 9), (8, 10), (9, 11), (10, 12),
    (13, 1), (13, 2), (1, 7), (2, 8),
)
EXTRA_BONES = ((1, 2), (7, 8))

# Official per-keypoint OKS scales (fraction of the object scale).
OKS_SCALES = np.array(
    [0.052, 0.158, 0.158, 0.144, 0.144, 0.124, 0.124, 0.214, 0.214, 0.174, 0.174, 0.178, 0.178,
     0.158],
    dtype=np.float64,
)

# Keypoints whose mirror image is the other side: used by flips in augmentation.
LEFT_RIGHT_PAIRS = ((1, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12))
