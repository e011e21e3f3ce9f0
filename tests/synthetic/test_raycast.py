"""Ray caster: closed-form distances against analytic answers and against marching the implicit
surfaces, culled scans against brute force, scan returns on the surfaces."""

import dataclasses

import numpy as np
import pytest

from voxelkp_jax.synthetic.lidar import (
    azimuths,
    culled_pairs,
    directions,
    inclinations,
    lidar_config,
    scan,
)
from voxelkp_jax.synthetic.primitives import (
    BOX,
    CAPSULE,
    CYLINDER,
    ELLIPSOID,
    KIND_NAMES,
    Primitives,
    rot_x,
    rot_z,
)
from voxelkp_jax.synthetic.raycast import (
    GROUND,
    NO_HIT,
    Ground,
    nearest_hits,
    surface_normals,
)

ORIGIN = np.zeros(3)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_sphere_distance_is_the_analytic_chord_entry():
    sphere = Primitives.ellipsoid((10.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    angles = np.linspace(-0.12, 0.12, 41)  # the sphere subtends asin(0.1) = 0.1002 rad
    dirs = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    hits = nearest_hits(ORIGIN, dirs, sphere, None)
    disc = 1.0 - 100.0 * np.sin(angles) ** 2
    expected = np.where(disc >= 0, 10.0 * np.cos(angles) - np.sqrt(np.maximum(disc, 0)), np.inf)
    np.testing.assert_allclose(hits.distance, expected, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(hits.index, np.where(disc >= 0, 0, NO_HIT))
    assert hits.distance[20] == pytest.approx(9.0)


def test_ground_plane_distance_and_slope():
    origin = np.array([0.0, 0.0, 2.0])
    ground = Ground(height=0.0, slope_x=0.05, slope_y=0.0)
    down = _unit([[1.0, 0.0, -np.tan(np.deg2rad(30))], [0.0, 0.0, -1.0], [1.0, 0.0, 0.1]])
    hits = nearest_hits(origin, down, Primitives.empty(), ground)
    # o + t d on z = 0.05 x:  2 + t dz = 0.05 t dx
    expected = 2.0 / (0.05 * down[:2, 0] - down[:2, 2])
    np.testing.assert_allclose(hits.distance[:2], expected, atol=1e-12)
    assert hits.distance[2] == np.inf and hits.index[2] == NO_HIT
    np.testing.assert_array_equal(hits.index[:2], GROUND)


def test_box_faces_and_normals():
    box = Primitives.box((5.0, 0.0, 0.0), (1.0, 2.0, 3.0), rot_z(0.0))
    dirs = _unit([[1.0, 0.0, 0.0], [1.0, 0.3, 0.0], [0.0, 1.0, 0.0]])
    hits = nearest_hits(ORIGIN, dirs, box, None)
    np.testing.assert_allclose(hits.distance[:2], [4.0, 4.0 / dirs[1, 0]], atol=1e-12)
    assert hits.index[2] == NO_HIT
    normals = surface_normals(hits.distance[:2, None] * dirs[:2], hits.index[:2], box, None)
    np.testing.assert_allclose(normals, [[-1, 0, 0], [-1, 0, 0]], atol=1e-12)


def test_sphere_normals_point_outward():
    sphere = Primitives.ellipsoid((6.0, 1.0, 0.5), (0.7, 0.7, 0.7))
    dirs = _unit(np.array([6.0, 1.0, 0.5]) + np.random.default_rng(0).normal(0, 0.2, (50, 3)))
    hits = nearest_hits(ORIGIN, dirs, sphere, None)
    hit = hits.index == 0
    points = hits.distance[hit, None] * dirs[hit]
    np.testing.assert_allclose(surface_normals(points, hits.index[hit], sphere, None),
                               (points - (6.0, 1.0, 0.5)) / 0.7, atol=1e-9)


def _random_primitive(kind: int, rng) -> Primitives:
    centre = rng.uniform([3, -4, -2], [12, 4, 2])
    rot = rot_z(rng.uniform(0, 2 * np.pi)) @ rot_x(rng.uniform(-1, 1))
    if kind == ELLIPSOID:
        return Primitives.ellipsoid(centre, rng.uniform(0.3, 1.5, 3), rot)
    if kind == BOX:
        return Primitives.box(centre, rng.uniform(0.3, 1.5, 3), rot)
    end = centre + rng.normal(0, 1.5, 3)
    make = Primitives.capsule if kind == CAPSULE else Primitives.cylinder
    return make(centre, end, rng.uniform(0.2, 0.8))


@pytest.mark.parametrize("kind", [ELLIPSOID, BOX, CAPSULE, CYLINDER], ids=KIND_NAMES)
def test_closed_form_matches_marching_the_implicit_surface(kind):
    """The first inside sample along the ray (2 mm steps), bisected, is the solver's distance."""
    rng = np.random.default_rng(kind)
    for _ in range(3):
        prim = _random_primitive(kind, rng)
        aim = prim.centres()[0] + rng.normal(0, 0.8, (40, 3))
        dirs = _unit(aim)
        got = nearest_hits(ORIGIN, dirs, prim, None).distance
        steps = np.arange(0.0, 17.0, 0.002)
        inside = np.stack([prim.contains(d * steps[:, None])[0] for d in dirs])  # [rays, steps]
        first = np.where(inside.any(axis=1), inside.argmax(axis=1), -1)
        np.testing.assert_array_equal(np.isfinite(got), first >= 0)
        for r in np.flatnonzero(first >= 0):
            lo, hi = steps[first[r] - 1], steps[first[r]]
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                lo, hi = (lo, mid) if prim.contains((dirs[r] * mid)[None])[0, 0] else (mid, hi)
            assert got[r] == pytest.approx(hi, abs=1e-9)


def _scene(rng) -> Primitives:
    parts = [_random_primitive(i % 4, rng) for i in range(40)]
    parts = [p.transformed(rot_z(rng.uniform(0, 2 * np.pi)), np.zeros(3)) for p in parts]
    parts += [
        Primitives.box((-20.0, 0.0, 2.0), (0.5, 30.0, 5.0)),  # a long wall straddling azimuth +-pi
        Primitives.box((0.0, 6.0, -2.0), (25.0, 2.0, 0.3), rot_x(0.03)),  # a sidewalk-like slab
        Primitives.ellipsoid((0.5, 0.0, 0.0), (1.0, 1.0, 1.0)),  # contains the sensor's (x, y)
    ]
    return Primitives.concat(parts)


def test_culled_pairs_give_exactly_the_brute_force_hits():
    config = lidar_config(num_beams=24, num_azimuths=360, position=(0.0, 0.0, 2.0))
    prims = _scene(np.random.default_rng(1))
    ground = Ground(0.0, 0.01, -0.02)
    origin, dirs = np.asarray(config.position), directions(config)
    brute = nearest_hits(origin, dirs, prims, ground)
    ray, prim = culled_pairs(config, prims)
    culled = nearest_hits(origin, dirs, prims, ground, ray, prim)
    assert ray.size < 0.5 * dirs.shape[0] * len(prims)
    np.testing.assert_array_equal(culled.index, brute.index)
    np.testing.assert_array_equal(culled.distance, brute.distance)
    assert np.sum(brute.index >= 0) > 1000


def test_noiseless_scan_returns_lie_on_the_surface():
    config = lidar_config(num_beams=32, num_azimuths=720, position=(0.0, 0.0, 2.0),
                          range_noise=0.0, drop_base=0.0, drop_far=0.0)
    sphere = Primitives.ellipsoid((8.0, 2.0, 1.0), (1.0, 1.0, 1.0), reflectivity=0.5).with_owner(3)
    result = scan(config, sphere, Ground(), np.random.default_rng(0))
    on_sphere = result.owner == 3
    xyz = result.points[:, :3].astype(float)
    np.testing.assert_allclose(np.linalg.norm(xyz[on_sphere] - (8.0, 2.0, 1.0), axis=1), 1.0,
                               atol=1e-5)
    np.testing.assert_allclose(xyz[~on_sphere, 2], 0.0, atol=1e-5)
    assert on_sphere.sum() > 20 and result.num_dropped == 0
    assert np.all(result.points[:, 3] >= 0) and np.all(result.points[:, 4] >= 0)
    assert np.linalg.norm(xyz[:, :2], axis=1).max() <= config.max_range
    # A surface seen head-on returns more intensity than the ground seen at a grazing angle.
    assert result.points[on_sphere, 3].mean() > result.points[~on_sphere, 3].mean()


def test_ray_drop_and_porosity_remove_about_their_share():
    config = lidar_config(num_beams=32, num_azimuths=720, position=(0.0, 0.0, 2.0),
                          drop_base=0.1, drop_far=0.0)
    bush = Primitives.ellipsoid((6.0, 0.0, 1.0), (1.0, 3.0, 1.5), porosity=0.5).with_owner(1)
    result = scan(config, bush, Ground(), np.random.default_rng(0))
    hits = nearest_hits(np.asarray(config.position), directions(config), bush, Ground())
    assert result.num_dropped / np.isfinite(hits.distance).sum() == pytest.approx(0.1, abs=0.02)
    solid = scan(config, dataclasses.replace(bush, porosity=np.zeros(1, np.float32)), Ground(),
                 np.random.default_rng(0))
    assert (result.owner == 1).sum() / (solid.owner == 1).sum() == pytest.approx(0.5, abs=0.06)


def test_beam_layout_is_waymo_like():
    config = lidar_config()
    inc = np.rad2deg(inclinations(config))
    assert inc.shape == (64,) and inc[0] == pytest.approx(2.4) and inc[-1] == pytest.approx(-17.6)
    gaps = -np.diff(inc)
    assert np.all(np.diff(gaps) > 0)
    assert gaps[-1] / gaps[0] == pytest.approx(config.beam_spacing_ratio, rel=0.1)
    az = azimuths(config)
    assert az.shape == (2650,) and az[0] < np.pi and np.all(np.diff(az) < 0)
    np.testing.assert_allclose(np.linalg.norm(directions(config), axis=1), 1.0)
