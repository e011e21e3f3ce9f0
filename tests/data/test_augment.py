
import numpy as np
import pytest

from support.tiny_scenes import make_scene
from voxelkp_jax.boxes import first_box_of_point, points_in_boxes, world_to_box
from voxelkp_jax.data.transforms import global_augment, object_augment
from voxelkp_jax.data.transforms.augment import augment_config, train_augmentation
from voxelkp_jax.data.transforms.global_augment import MIRROR_SLOTS
from voxelkp_jax.keypoints import LEFT_RIGHT_PAIRS, NAMES

ATOL = 2e-5


def _keypoints_local(frame):
    return world_to_box(frame.keypoints, frame.boxes[:, None])


def _points_local(frame):
    """Box-frame coordinates of each object's points, box by box (points in box order)."""
    owner = first_box_of_point(frame.points[:, :3], frame.boxes)
    return [world_to_box(frame.points[owner == j, :3], frame.boxes[j])
            for j in range(frame.num_boxes)]


def _assert_keypoints_inside(frame):
    local = _keypoints_local(frame)
    assert np.all(np.abs(local) <= frame.boxes[:, None, 3:6] / 2 + 1e-5)


def test_mirror_slots_swap_left_and_right_names():
    for slot, partner in enumerate(MIRROR_SLOTS):
        swapped = NAMES[slot].replace("left", "@").replace("right", "left").replace("@", "right")
        assert NAMES[partner] == swapped
    assert sorted(MIRROR_SLOTS) == list(range(14)) and len(LEFT_RIGHT_PAIRS) == 6


@pytest.mark.parametrize("axis", [0, 1])
def test_mirror_mirrors_box_frame_and_swaps_sides(axis):
    frame = make_scene(0)
    out = global_augment.mirror(frame, axis)
    sign = np.ones(3)
    sign[axis] = -1
    # The new heading points along the mirrored forward direction.
    forward = np.stack([np.cos(frame.boxes[:, 6]), np.sin(frame.boxes[:, 6])], -1) * sign[:2]
    heading = np.stack([np.cos(out.boxes[:, 6]), np.sin(out.boxes[:, 6])], -1)
    np.testing.assert_allclose(heading, forward, atol=1e-6)
    # In the box frame a mirror negates the lateral axis; the person's left slot is the old right
    # one.
    expected = _keypoints_local(frame)[:, MIRROR_SLOTS] * [1, -1, 1]
    np.testing.assert_allclose(_keypoints_local(out), expected, atol=ATOL)
    np.testing.assert_array_equal(out.visibility, frame.visibility[:, MIRROR_SLOTS])
    for before, after in zip(_points_local(frame), _points_local(out), strict=True):
        np.testing.assert_allclose(after, before * [1, -1, 1], atol=ATOL)
    assert out.num_points == frame.num_points
    twice = global_augment.mirror(out, axis)
    np.testing.assert_allclose(twice.keypoints, frame.keypoints, atol=1e-6)
    np.testing.assert_array_equal(twice.visibility, frame.visibility)


def test_rotation_keeps_box_frame_coordinates():
    frame = make_scene(1)
    out = global_augment.rotate(frame, 2.5)
    np.testing.assert_allclose(_keypoints_local(out), _keypoints_local(frame), atol=ATOL)
    for before, after in zip(_points_local(frame), _points_local(out), strict=True):
        np.testing.assert_allclose(after, before, atol=ATOL)
    np.testing.assert_allclose(np.linalg.norm(out.points[:, :2], axis=1),
                               np.linalg.norm(frame.points[:, :2], axis=1), atol=ATOL)
    assert np.all(np.abs(out.boxes[:, 6]) <= np.pi)


def test_scaling_scales_box_frame_coordinates():
    frame = make_scene(2)
    out = global_augment.scale(frame, 1.04)
    np.testing.assert_allclose(_keypoints_local(out), _keypoints_local(frame) * 1.04, atol=ATOL)
    for before, after in zip(_points_local(frame), _points_local(out), strict=True):
        np.testing.assert_allclose(after, before * 1.04, atol=ATOL)
    np.testing.assert_allclose(out.boxes[:, 3:6], frame.boxes[:, 3:6] * 1.04, rtol=1e-6)
    with pytest.raises(ValueError, match="positive"):
        global_augment.scale(frame, 0.0)


def test_object_transform_moves_every_object_about_its_own_centre():
    frame = make_scene(3, num_humans=4)
    angles = np.array([0.1, -0.2, 0.15, 0.05, -0.1])
    factors = np.array([0.95, 1.05, 1.0, 0.97, 1.02])
    out = object_augment.transform_objects(frame, angles, factors)
    np.testing.assert_allclose(out.boxes[:, :3], frame.boxes[:, :3], atol=1e-6)
    np.testing.assert_allclose(out.boxes[:, 3:6], frame.boxes[:, 3:6] * factors[:, None], rtol=1e-6)
    np.testing.assert_allclose(np.angle(np.exp(1j * (out.boxes[:, 6] - frame.boxes[:, 6]))), angles,
                               atol=1e-6)
    np.testing.assert_allclose(_keypoints_local(out),
                               _keypoints_local(frame) * factors[:, None, None], atol=ATOL)
    for j, (before, after) in enumerate(zip(_points_local(frame), _points_local(out), strict=True)):
        assert len(before) == len(after) == 40
        np.testing.assert_allclose(after, before * factors[j], atol=ATOL)
    _assert_keypoints_inside(out)
    background = first_box_of_point(frame.points[:, :3], frame.boxes) < 0
    np.testing.assert_array_equal(out.points[background], frame.points[background])
    np.testing.assert_array_equal(out.points[:, 3:], frame.points[:, 3:])


def test_object_transform_of_one_object_leaves_the_others():
    frame = make_scene(4)
    angles = np.zeros(frame.num_boxes)
    angles[1] = 0.3
    out = object_augment.transform_objects(frame, angles, 1.0)
    owner = first_box_of_point(frame.points[:, :3], frame.boxes)
    np.testing.assert_allclose(out.points[owner != 1], frame.points[owner != 1], atol=1e-5)
    assert np.abs(out.points[owner == 1] - frame.points[owner == 1]).max() > 0.01
    np.testing.assert_allclose(np.delete(out.keypoints, 1, 0), np.delete(frame.keypoints, 1, 0),
                               atol=1e-5)


@pytest.mark.parametrize("transform", [object_augment.random_object_rotation,
                                       object_augment.random_object_scaling])
def test_random_object_transforms_touch_every_object(transform):
    frame = make_scene(5, num_humans=5)
    out = transform(frame, np.random.default_rng(0))
    changed = np.any(np.abs(out.boxes - frame.boxes) > 1e-6, axis=1)
    assert changed.all()
    for before, after in zip(_points_local(frame), _points_local(out), strict=True):
        assert len(after) == len(before)


def test_frustum_dropout_cuts_only_slices_near_faces():
    frame = make_scene(6, num_humans=5, points_per_human=400)
    out = object_augment.frustum_dropout(frame, np.random.default_rng(1), prob=1.0,
                                         max_fraction=0.2)
    assert out.num_points < frame.num_points
    owner = first_box_of_point(frame.points[:, :3], frame.boxes)
    # Intensities are distinct, so they name points.
    kept = np.isin(frame.points[:, 3], out.points[:, 3])
    assert kept[owner < 0].all()
    axis, side = np.array([2, 2, 1, 1]), np.array([1, -1, 1, -1])
    for j in range(frame.num_boxes):
        local = world_to_box(frame.points[owner == j, :3], frame.boxes[j])
        # 0.5 at the face, 0 at the centre.
        depth = side * local[:, axis] / frame.boxes[j, 3:6][axis]
        k = kept[owner == j]
        deep = np.all(depth < 0.5 - 0.2, axis=1)
        assert np.all(k[deep]), "a point deeper than any cut was dropped"
        # Every dropped point is beyond, in some direction, all the kept points.
        deepest_kept = depth[k].max(axis=0)
        assert np.all(np.any(depth[~k] > deepest_kept, axis=1))
    same = object_augment.frustum_dropout(frame, np.random.default_rng(1), prob=0.0)
    assert same is frame


def test_inter_object_noise_adds_copies_inside_other_boxes():
    frame = make_scene(7, num_humans=3)
    out = object_augment.inter_object_noise(frame, np.random.default_rng(2), prob=1.0, fraction=0.1)
    np.testing.assert_array_equal(out.points[:frame.num_points], frame.points)
    added = out.points[frame.num_points:]
    assert len(added) == 4 * frame.num_boxes  # every object receives 10 % of another's 40 points
    assert points_in_boxes(added[:, :3], frame.boxes).sum(axis=1).min() == 1
    np.testing.assert_array_equal(out.keypoints, frame.keypoints)
    alone = make_scene(7, num_humans=1, with_vehicle=False)
    assert object_augment.inter_object_noise(alone, np.random.default_rng(2), prob=1.0) is alone


def test_point_jitter_adds_noisy_copies():
    frame = make_scene(8)
    out = object_augment.point_jitter(frame, np.random.default_rng(3), prob=1.0, fraction=0.2,
                                      sigma=0.2)
    np.testing.assert_array_equal(out.points[:frame.num_points], frame.points)
    added = out.points[frame.num_points:]
    assert len(added) == 8 * frame.num_boxes
    assert np.all(np.isin(added[:, 3], frame.points[:, 3]))
    exact = object_augment.point_jitter(frame, np.random.default_rng(3), prob=1.0, sigma=0.0)
    copies = exact.points[frame.num_points:]
    order = np.argsort(frame.points[:, 3])
    originals = frame.points[order[np.searchsorted(frame.points[order, 3], copies[:, 3])]]
    np.testing.assert_allclose(copies, originals, atol=1e-5)


def test_train_augmentation_is_deterministic_and_keeps_keypoints_in_their_boxes():
    frame = make_scene(9, num_humans=4)
    augment = train_augmentation()
    a = augment(frame, np.random.default_rng(11))
    b = augment(frame, np.random.default_rng(11))
    c = augment(frame, np.random.default_rng(12))
    for field in ("points", "boxes", "keypoints", "visibility"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.boxes, c.boxes)
    for out in (a, c):
        assert out.num_boxes == frame.num_boxes
        _assert_keypoints_inside(out)
        # The combined factor of each box is its size ratio; up to it (and a mirror), keypoints keep
        # their box-frame position.
        ratio = (out.boxes[:, 3] / frame.boxes[:, 3])[:, None, None]
        np.testing.assert_allclose(out.boxes[:, 3:6] / frame.boxes[:, 3:6],
                                   ratio[:, :, 0].repeat(3, 1), rtol=1e-5)
        local = _keypoints_local(frame) * ratio
        mirrored = local[:, MIRROR_SLOTS] * [1, -1, 1]
        got = _keypoints_local(out)
        assert np.allclose(got, local, atol=1e-4) or np.allclose(got, mirrored, atol=1e-4)


def test_config_validation():
    with pytest.raises(ValueError, match="mirror_x_prob"):
        augment_config(mirror_x_prob=1.5)
    with pytest.raises(ValueError, match="scale_range"):
        augment_config(scale_range=(1.1, 1.0))
    off = augment_config(mirror_x_prob=0, mirror_y_prob=0, max_rotation=0, scale_range=(1, 1),
                         max_object_rotation=0, object_scale_range=(1, 1), frustum_dropout_prob=0,
                         inter_object_noise_prob=0, jitter_prob=0)
    frame = make_scene(10)
    out = train_augmentation(off)(frame, np.random.default_rng(0))
    np.testing.assert_allclose(out.points, frame.points, atol=1e-5)
    np.testing.assert_allclose(out.keypoints, frame.keypoints, atol=1e-5)


def test_frames_without_boxes_or_points_pass_through():
    scene = make_scene(11)
    no_boxes = scene.select_boxes(np.zeros(scene.num_boxes, bool))
    no_points = scene.replace(points=np.zeros((0, 5), np.float32))
    augment = train_augmentation()
    for frame in (no_boxes, no_points, no_points.select_boxes(np.zeros(scene.num_boxes, bool))):
        out = augment(frame, np.random.default_rng(0))
        assert (out.num_boxes, out.num_points) == (frame.num_boxes, frame.num_points)


# Per-object independence: over many generator seeds on one scene, what each object got must not
# be tied to what the others got. A draw shared by all objects of a frame makes every pair of
# objects agree (correlation 1); independent draws give correlations near 0 (about +-0.06 here).
TRIALS = 300
INDEPENDENT = 0.25


def _trials(transform, frame, measure):
    """[TRIALS, M] `measure(frame, out)` of `transform` under seeds 0..TRIALS-1."""
    return np.array([measure(frame, transform(frame, np.random.default_rng(seed)))
                     for seed in range(TRIALS)], np.float64)


def _assert_independent_across_objects(values):
    """values: [TRIALS, M]; every object varies, and no two objects vary together."""
    assert np.all(values.std(axis=0) > 0), "an object got the same draw in every trial"
    correlation = np.corrcoef(values.T)[np.triu_indices(values.shape[1], 1)]
    assert np.abs(correlation).max() < INDEPENDENT, correlation


def _intensity_owner(frame):
    """Owner box of each intensity value of `frame` (intensities are distinct: they name points)."""
    owner = first_box_of_point(frame.points[:, :3], frame.boxes)
    return dict(zip(frame.points[:, 3].tolist(), owner.tolist(), strict=True))


def _added_per_source_object(frame, out):
    """[M] points added by `out`, counted by the object whose point each one copies."""
    owner_of = _intensity_owner(frame)
    sources = [owner_of[i] for i in out.points[frame.num_points:, 3].tolist()]
    return np.bincount(np.array(sources, np.int64)[np.array(sources) >= 0],
                       minlength=frame.num_boxes)


def _added_per_target_object(frame, out):
    """[M] points added by `out` that lie inside each object's box."""
    added = first_box_of_point(out.points[frame.num_points:, :3], frame.boxes)
    return np.bincount(added[added >= 0], minlength=frame.num_boxes)


def test_object_rotation_and_scale_are_drawn_per_object():
    frame = make_scene(12, num_humans=5, points_per_human=10)
    turn = _trials(object_augment.random_object_rotation, frame,
                   lambda a, b: np.angle(np.exp(1j * (b.boxes[:, 6] - a.boxes[:, 6]))))
    _assert_independent_across_objects(turn)
    np.testing.assert_allclose(turn.std(axis=0), np.pi / 20 / np.sqrt(3), rtol=0.15)
    size = _trials(object_augment.random_object_scaling, frame,
                   lambda a, b: b.boxes[:, 3] / a.boxes[:, 3])
    _assert_independent_across_objects(size)
    np.testing.assert_allclose(size.mean(axis=0), 1.0, atol=0.01)


def test_frustum_dropout_is_decided_and_sized_per_object():
    frame = make_scene(13, num_humans=5, points_per_human=200)
    owner = first_box_of_point(frame.points[:, :3], frame.boxes)

    def dropped_share(a, b):
        kept = np.isin(a.points[:, 3], b.points[:, 3])
        return np.array([1 - kept[owner == j].mean() for j in range(a.num_boxes)])

    prob = 0.25
    share = _trials(lambda f, rng: object_augment.frustum_dropout(f, rng, prob=prob), frame,
                    dropped_share)
    cut = share > 0
    _assert_independent_across_objects(cut)
    # Scene points fill 90 % of each box, so a cut less than 0.05 of the extent deep (a quarter
    # of U[0, 0.2]) drops none.
    np.testing.assert_allclose(cut.mean(axis=0), 1 - (1 - 0.75 * prob) ** 4, atol=0.08)
    # The depth of each cut is each object's own: among trials where two objects were both cut,
    # how much each lost is unrelated.
    for a, b in [(0, 1), (2, 3), (4, 5)]:
        both = cut[:, a] & cut[:, b]
        assert both.sum() > 60
        assert abs(np.corrcoef(share[both, a], share[both, b])[0, 1]) < INDEPENDENT + 0.1


def test_inter_object_noise_picks_targets_and_sources_per_object():
    frame = make_scene(14, num_humans=5, points_per_human=20)
    prob = 0.5
    transform = lambda f, rng: object_augment.inter_object_noise(f, rng, prob=prob, fraction=0.1)
    received = _trials(transform, frame, _added_per_target_object) > 0
    _assert_independent_across_objects(received)
    np.testing.assert_allclose(received.mean(axis=0), prob, atol=0.1)
    # Which object a target copies from is drawn per target: the two targets' sources range over
    # all pairs, not over one shared draw's few.
    pairs = set()
    for seed in range(TRIALS):
        out = transform(frame, np.random.default_rng(seed))
        inside = _added_per_target_object(frame, out)
        if inside[0] and inside[1]:
            owner_of = _intensity_owner(frame)
            target = first_box_of_point(out.points[frame.num_points:, :3], frame.boxes)
            copied = out.points[frame.num_points:, 3]
            pairs.add(tuple(owner_of[copied[target == t][0]] for t in (0, 1)))
    assert len(pairs) >= 20  # of the 5 x 5 possible (source of 0, source of 1)


def test_point_jitter_is_decided_per_object():
    frame = make_scene(15, num_humans=5, points_per_human=20)
    prob = 0.5
    jittered = _trials(lambda f, rng: object_augment.point_jitter(f, rng, prob=prob), frame,
                       _added_per_source_object) > 0
    _assert_independent_across_objects(jittered)
    np.testing.assert_allclose(jittered.mean(axis=0), prob, atol=0.1)
