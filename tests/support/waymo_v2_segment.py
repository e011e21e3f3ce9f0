"""A small Waymo v2 segment on disk, with the official column names and types, from known points.

Range images are made the other way round from decoding: known vehicle-frame points (placed on pixel
centres) are projected back through a known extrinsic and known inclinations into a range image, so
the decoded points must equal the originals.
"""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.spatial.transform import Rotation

from voxelkp_jax.data.waymo.range_image import beam_inclinations

SEG = "segment-123_with_camera_labels"
STRING, INT64, INT8, INT32 = pa.string(), pa.int64(), pa.int8(), pa.int32()
F64, F32 = pa.float64(), pa.float32()

# Keypoint type id of each of the 14 slots, copied from the table in docs/design.md, Keypoints.
TYPE_IDS_BY_SLOT = [1, 5, 13, 6, 14, 7, 15, 8, 16, 9, 17, 10, 18, 20]


def pose_matrix(roll, pitch, yaw, translation):
    """[4, 4] rotation Rz(yaw) Ry(pitch) Rx(roll) and translation, built with scipy."""
    e = np.eye(4)
    e[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    e[:3, 3] = translation
    return e


def column_azimuth(width):
    """Vehicle-frame azimuth of each column (docs/design.md, Data; before subtracting the yaw)."""
    return (2 * (width - np.arange(width) - 0.5) / width - 1) * np.pi


def points_on_pixels(rng, extrinsic, inclinations, width, n):
    """n vehicle-frame points on distinct pixel centres: [n, 5] float64 and their (row, col)."""
    height = len(inclinations)
    pixels = rng.choice(height * width, size=n, replace=False)
    rows, cols = pixels // width, pixels % width
    yaw = np.arctan2(extrinsic[1, 0], extrinsic[0, 0])
    distance = rng.uniform(2, 60, n).astype(np.float32).astype(np.float64)
    az = column_azimuth(width)[cols] - yaw
    inc = inclinations[rows]
    sensor = distance[:, None] * np.stack([np.cos(az) * np.cos(inc), np.sin(az) * np.cos(inc),
                                           np.sin(inc)], -1)
    vehicle = sensor @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    features = rng.uniform(0, 1, (n, 2)).astype(np.float32).astype(np.float64)
    return np.concatenate([vehicle, features], -1), rows, cols


def project(points, extrinsic, inclinations, width):
    """The inverse of decoding: vehicle-frame points [n, 5] -> range image [H, W, 4], pixels."""
    sensor = (points[:, :3] - extrinsic[:3, 3]) @ extrinsic[:3, :3]
    distance = np.linalg.norm(sensor, axis=-1)
    inc = np.arcsin(sensor[:, 2] / distance)
    rows = np.argmin(np.abs(inclinations[None, :] - inc[:, None]), axis=1)
    yaw = np.arctan2(extrinsic[1, 0], extrinsic[0, 0])
    az = np.mod(np.arctan2(sensor[:, 1], sensor[:, 0]) + yaw + np.pi, 2 * np.pi) - np.pi
    cols = np.rint(width - 0.5 - width * (az / np.pi + 1) / 2).astype(int) % width
    image = np.zeros((len(inclinations), width, 4), np.float32)
    image[rows, cols, 0] = distance
    image[rows, cols, 1:3] = points[:, 3:5]
    image[rows, cols, 3] = np.where(in_no_label_zone(rows * width + cols), 1.0, -1.0)
    return image, rows, cols


def in_no_label_zone(pixels):
    """Which pixels (flat indices) `project` marks as in a no-label zone: every fifth."""
    return pixels % 5 == 0


def row_major(points, rows, cols, width):
    return points[np.argsort(rows * width + cols)]


# laser name -> (extrinsic, height, width, ascending inclination values or None, min, max)
LASERS = {
    1: (pose_matrix(0.0, 0.01, 0.02, [1.43, 0.0, 2.18]), 8, 40,
        -0.3 + 0.34 * np.linspace(0, 1, 8) ** 1.5, -0.3, 0.04),
    2: (pose_matrix(0.0, 0.2, 0.0, [4.07, 0.0, 0.69]), 4, 16, None, -1.57, 0.3),
    3: (pose_matrix(0.0, 0.2, 1.57, [3.25, 1.03, 0.98]), 4, 16, None, -1.57, 0.3),
    4: (pose_matrix(0.0, 0.2, -1.57, [3.25, -1.03, 0.98]), 4, 16, None, -1.57, 0.3),
    5: (pose_matrix(0.0, 0.2, 3.14, [-1.16, 0.0, 0.91]), 4, 16, None, -1.57, 0.3),
}
TIMESTAMPS = (3000, 1000, 2000)  # file order, deliberately not sorted

BOXES = [  # (timestamp, object id, center, size, heading, Waymo box type)
    (1000, "ped", (5.0, 1.0, 0.9), (0.8, 0.7, 1.8), 0.3, 2),
    (1000, "car", (12.0, -3.0, 0.8), (4.5, 1.9, 1.6), -0.2, 1),
    (2000, "cyc", (8.0, 2.0, 0.9), (1.8, 0.6, 1.7), 1.0, 4),
    (2000, "sign", (20.0, 6.0, 2.0), (0.2, 0.8, 0.8), 0.0, 3),
    (2000, "ped", (5.1, 1.0, 0.9), (0.8, 0.7, 1.8), 0.3, 2),
    (3000, "thing", (9.0, 9.0, 0.5), (1.0, 1.0, 1.0), 0.0, 0),
]
HKP = [  # (timestamp, object id, types, is_occluded); locations are generated
    # Type 3 (left eye) has no slot; a null occlusion flag reads as false (an unset proto bool).
    (1000, "ped", [1, 5, 3, 20], [None, True, False, True]),
    (2000, "cyc", TYPE_IDS_BY_SLOT[::-1], [i % 3 == 0 for i in range(14)]),
    (3000, "ghost", [1, 13], [False, False]),  # no box: dropped and counted
]


def hkp_locations(timestamp, object_id, types):
    seed = timestamp + sum(map(ord, object_id))
    return np.random.default_rng(seed).uniform(-10, 10, (len(types), 3))


def write_parquet(path, columns):
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {name: pa.array(values, type) for name, (values, type) in columns.items()}
    # With page checksums, as a reader can verify them (whether Waymo's files carry them or not).
    pq.write_table(pa.table(arrays), path, row_group_size=3, write_page_checksum=True)


def segment_keys(segment, n, **more):
    return {"key.segment_context_name": ([segment] * n, STRING), **more}


def range_images(seed):
    """(timestamp, laser, return) -> (range image, points in decode order, their pixels)."""
    rng = np.random.default_rng(seed)
    out = {}
    for ts in TIMESTAMPS:
        for laser, (extrinsic, height, width, values, low, high) in LASERS.items():
            incl = beam_inclinations(height, low, high, values)
            for ret in (1, 2):
                points, rows, cols = points_on_pixels(rng, extrinsic, incl, width, 10 + ret)
                image, _, _ = project(points, extrinsic, incl, width)
                out[ts, laser, ret] = (image, row_major(points, rows, cols, width),
                                       np.sort(rows * width + cols))
    return out


def frame_pose(ts):
    """The vehicle drives along x at 10 m/s, turning at 1 rad/s (timestamps in microseconds)."""
    return pose_matrix(0.0, 0.0, 1e-6 * ts, [1e-5 * ts, 3.0, 0.0])


def top_pixel_poses(ts):
    """[H, W, 6] poses of the TOP lidar's pixels: up to 0.1 s before and after the frame time."""
    height, width = LASERS[1][1:3]
    dt = np.linspace(-0.1e6, 0.1e6, width)[None, :].repeat(height, 0)
    poses = np.zeros((height, width, 6))
    poses[..., 2] = 1e-6 * (ts + dt)
    poses[..., 3] = 1e-5 * (ts + dt)
    poses[..., 4] = 3.0
    return poses


def write_segment(root, split="validation", hkp_type=INT8, drop_columns=(), boxes=BOXES, hkp=HKP,
                  segment=SEG, edit_images=None):
    """Writes the segment's files under `root/split`; `edit_images`, given, changes the
    `range_images` dict in place first (to write corrupt values). Returns that dict."""
    images = range_images(0)
    if edit_images is not None:
        edit_images(images)
    lidar_keys = [(ts, laser) for ts in TIMESTAMPS for laser in LASERS]
    lidar = segment_keys(segment, len(lidar_keys), **{
        "key.frame_timestamp_micros": ([ts for ts, _ in lidar_keys], INT64),
        "key.laser_name": ([laser for _, laser in lidar_keys], INT8)})
    for ret in (1, 2):
        prefix = f"[LiDARComponent].range_image_return{ret}"
        ret_images = [images[k + (ret,)][0] for k in lidar_keys]
        lidar[f"{prefix}.values"] = ([image.ravel() for image in ret_images], pa.list_(F32))
        lidar[f"{prefix}.shape"] = ([image.shape for image in ret_images], pa.list_(INT32))

    calib = "[LiDARCalibrationComponent]"
    calibration = segment_keys(segment, len(LASERS), **{
        "key.laser_name": (list(LASERS), INT8),
        f"{calib}.extrinsic.transform": ([e.ravel() for e, *_ in LASERS.values()], pa.list_(F64)),
        f"{calib}.beam_inclination.min": ([v[4] for v in LASERS.values()], F64),
        f"{calib}.beam_inclination.max": ([v[5] for v in LASERS.values()], F64),
        f"{calib}.beam_inclination.values": ([v[3] for v in LASERS.values()], pa.list_(F64))})

    box = "[LiDARBoxComponent]"
    box_columns = segment_keys(segment, len(boxes), **{
        "key.frame_timestamp_micros": ([b[0] for b in boxes], INT64),
        "key.laser_object_id": ([b[1] for b in boxes], STRING),
        **{f"{box}.box.center.{a}": ([b[2][i] for b in boxes], F64) for i, a in enumerate("xyz")},
        **{f"{box}.box.size.{a}": ([b[3][i] for b in boxes], F64) for i, a in enumerate("xyz")},
        f"{box}.box.heading": ([b[4] for b in boxes], F64),
        f"{box}.type": ([b[5] for b in boxes], INT8),
        f"{box}.num_lidar_points_in_box": ([7] * len(boxes), INT64)})

    kp = "[LiDARHumanKeypointsComponent].lidar_keypoints[*]"
    locations = [hkp_locations(ts, oid, types) for ts, oid, types, _ in hkp]
    hkp_columns = segment_keys(segment, len(hkp), **{
        "key.frame_timestamp_micros": ([h[0] for h in hkp], INT64),
        "key.laser_object_id": ([h[1] for h in hkp], STRING),
        f"{kp}.type": ([h[2] for h in hkp], pa.list_(hkp_type)),
        **{f"{kp}.keypoint_3d.location_m.{a}": ([loc[:, i] for loc in locations], pa.list_(F64))
           for i, a in enumerate("xyz")},
        f"{kp}.keypoint_3d.visibility.is_occluded": ([h[3] for h in hkp], pa.list_(pa.bool_()))})

    top_height, top_width = LASERS[1][1:3]
    pose = "[LiDARPoseComponent].range_image_return1"
    lidar_pose = segment_keys(segment, len(TIMESTAMPS), **{
        "key.frame_timestamp_micros": (list(TIMESTAMPS), INT64),
        "key.laser_name": ([1] * len(TIMESTAMPS), INT8),
        f"{pose}.values": ([top_pixel_poses(ts).astype(np.float32).ravel() for ts in TIMESTAMPS],
                           pa.list_(F32)),
        f"{pose}.shape": ([(top_height, top_width, 6)] * len(TIMESTAMPS), pa.list_(INT32))})
    vehicle_pose = segment_keys(segment, len(TIMESTAMPS), **{
        "key.frame_timestamp_micros": (list(TIMESTAMPS), INT64),
        "[VehiclePoseComponent].world_from_vehicle.transform": (
            [frame_pose(ts).ravel() for ts in TIMESTAMPS], pa.list_(F64))})

    for component, columns in (("lidar", lidar), ("lidar_calibration", calibration),
                               ("lidar_box", box_columns), ("lidar_hkp", hkp_columns),
                               ("lidar_pose", lidar_pose), ("vehicle_pose", vehicle_pose)):
        columns = {k: v for k, v in columns.items() if k not in drop_columns}
        write_parquet(root / split / component / f"{segment}.parquet", columns)
    return images
