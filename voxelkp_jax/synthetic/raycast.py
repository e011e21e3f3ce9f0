"""Exact ray-primitive intersection, vectorised over (ray, primitive) pairs, and nearest-hit search.

All rays start at one origin (the sensor). A caller supplies which pairs to test (every pair for a
few rays, or the culled pairs of a whole scan); each pair's first hit distance is solved in closed
form and the nearest over a ray's pairs wins, which is what makes occlusion true. The ground is the
plane `z = g0 + gx x + gy y`, tested against every ray.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from voxelkp_jax.synthetic.primitives import (
    BOX,
    CAPSULE,
    CYLINDER,
    ELLIPSOID,
    Primitives,
)

GROUND = -1  # primitive index of a ground hit
NO_HIT = -2  # primitive index of a ray that hits nothing
_EPS = 1e-9


@dataclasses.dataclass(frozen=True)
class Ground:
    """The ground plane `z = height + slope_x * x + slope_y * y` and its reflectivity."""

    height: float = 0.0
    slope_x: float = 0.0
    slope_y: float = 0.0
    reflectivity: float = 0.1

    def z_at(self, x, y):
        return self.height + self.slope_x * np.asarray(x) + self.slope_y * np.asarray(y)

    @property
    def normal(self) -> np.ndarray:
        n = np.array([-self.slope_x, -self.slope_y, 1.0])
        return n / np.linalg.norm(n)


def _dot(a, b):
    """Row-wise dot products of [..., 3] arrays."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _apply(mat, v):
    """mat @ v for [K, 3, 3] matrices and [K, 3] vectors (no batched matmul of tiny matrices)."""
    return mat[:, :, 0] * v[:, :1] + mat[:, :, 1] * v[:, 1:2] + mat[:, :, 2] * v[:, 2:]


def _first_positive(t):
    return np.where(t > _EPS, t, np.inf)


# Each solver gets the shared origin `o` [3], the pairs' unit directions `d` [K, 3], the pairs'
# primitive rows `pr` [K] and the primitive table `p`. Everything that depends only on the primitive
# (the origin in its frame, segment terms) is computed once per primitive, then gathered per pair.


def _t_ellipsoid(o, d, pr, p: Primitives):
    to_unit = np.swapaxes(p.rot, 1, 2) / p.size[:, :, None]  # world -> unit-sphere frame
    ol = _apply(to_unit, o - p.p0)
    dl = _apply(to_unit[pr], d)
    olp = ol[pr]
    a, b, c = _dot(dl, dl), _dot(olp, dl), (_dot(ol, ol) - 1.0)[pr]
    disc = b * b - a * c
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    return np.where(disc >= 0, _first_positive(t), np.inf)


def _t_box(o, d, pr, p: Primitives):
    to_local = np.swapaxes(p.rot, 1, 2)
    ol = _apply(to_local, o - p.p0)[pr]
    dl = _apply(to_local[pr], d)
    inv = 1.0 / np.where(np.abs(dl) < 1e-12, 1e-12, dl)
    half = p.size[pr]
    t1, t2 = (-half - ol) * inv, (half - ol) * inv
    near = np.minimum(t1, t2).max(axis=-1)
    far = np.maximum(t1, t2).min(axis=-1)
    return np.where(near <= far, _first_positive(near), np.inf)


def _segment_terms(o, d, pr, p: Primitives):
    """Side-surface solution shared by capsules and cylinders (unit `d`)."""
    ba, oa = p.p1 - p.p0, o - p.p0
    baba, baoa, r = _dot(ba, ba), _dot(ba, oa), p.size[:, 0]
    bard, rdoa = _dot(ba[pr], d), _dot(oa[pr], d)
    baba_k, baoa_k = baba[pr], baoa[pr]
    a = baba_k - bard * bard
    b = baba_k * rdoa - baoa_k * bard
    c = (baba * _dot(oa, oa) - baoa * baoa - r * r * baba)[pr]
    h = b * b - a * c
    safe_a = np.where(np.abs(a) > 1e-12, a, 1.0)
    t_side = (-b - np.sqrt(np.maximum(h, 0.0))) / safe_a
    y = baoa_k + t_side * bard  # axial coordinate of the side hit, times |ba|
    side_ok = (h >= 0) & (np.abs(a) > 1e-12) & (y > 0) & (y < baba_k)
    return oa, baba_k, bard, baoa_k, rdoa, r, h, t_side, y, side_ok


def _t_capsule(o, d, pr, p: Primitives):
    oa, baba, bard, baoa, rdoa, r, h, t_side, y, side_ok = _segment_terms(o, d, pr, p)
    # Off the side, the first hit is on the end sphere of the side the ray meets the axis line.
    ob = o - p.p1
    at_a = y <= 0
    b2 = np.where(at_a, rdoa, _dot(ob[pr], d))
    c2 = np.where(at_a, _dot(oa, oa)[pr], _dot(ob, ob)[pr]) - (r * r)[pr]
    h2 = b2 * b2 - c2
    t_cap = np.where(h2 >= 0, -b2 - np.sqrt(np.maximum(h2, 0.0)), np.inf)
    t = np.where(side_ok, t_side, t_cap)
    return np.where(h >= 0, _first_positive(t), np.inf)


def _t_cylinder(o, d, pr, p: Primitives):
    oa, baba, bard, baoa, rdoa, r, h, t_side, y, side_ok = _segment_terms(o, d, pr, p)
    t = np.where(side_ok, _first_positive(t_side), np.inf)
    safe_bard = np.where(np.abs(bard) > 1e-12, bard, 1e-12)
    ob = o - p.p1
    r2 = (r * r)[pr]
    for axial, oe, oe_d in ((0.0, oa, rdoa), (baba, ob, _dot(ob[pr], d))):
        t_end = (axial - baoa) / safe_bard
        # squared distance from the end centre of the point where the ray crosses the end plane
        q2 = _dot(oe, oe)[pr] + 2 * t_end * oe_d + t_end * t_end
        t = np.minimum(t, np.where(q2 <= r2, _first_positive(t_end), np.inf))
    return t


_SOLVERS = {ELLIPSOID: _t_ellipsoid, BOX: _t_box, CAPSULE: _t_capsule, CYLINDER: _t_cylinder}


def pair_distances(origin: np.ndarray, dirs: np.ndarray, prims: Primitives, pair_ray: np.ndarray,
                   pair_prim: np.ndarray) -> np.ndarray:
    """First-hit distance of each (ray, primitive) pair.

    Args:
      origin: [3] ray origin.
      dirs: [R, 3] unit ray directions.
      prims: the P primitives.
      pair_ray, pair_prim: [K] int, the pairs.
    Returns:
      [K] float64 distance along the ray to the first surface hit in front of the origin, inf if
      none.
    """
    t = np.full(pair_ray.shape[0], np.inf)
    pair_kind = prims.kind[pair_prim]
    for kind, solve in _SOLVERS.items():
        sel = np.flatnonzero(pair_kind == kind)
        if sel.size:
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                t[sel] = solve(origin, dirs[pair_ray[sel]], pair_prim[sel], prims)
    return t


def _take(prims: Primitives, idx: np.ndarray) -> Primitives:
    return Primitives(**{f.name: getattr(prims, f.name)[idx]
                         for f in dataclasses.fields(Primitives)})


def ground_distances(origin: np.ndarray, dirs: np.ndarray, ground: Ground | None) -> np.ndarray:
    """[R] distance along each ray to the ground plane (inf if it points away or there is none)."""
    if ground is None:
        return np.full(dirs.shape[0], np.inf)
    rise = dirs[:, 2] - ground.slope_x * dirs[:, 0] - ground.slope_y * dirs[:, 1]
    gap = float(ground.z_at(origin[0], origin[1])) - origin[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = gap / rise
    return np.where((rise < 0) & (t > _EPS), t, np.inf)


@dataclasses.dataclass(frozen=True)
class Hits:
    """Nearest hit per ray: `distance` [R] (inf: none), `index` [R] (primitive, GROUND, NO_HIT)."""

    distance: np.ndarray
    index: np.ndarray


def nearest_hits(origin, dirs, prims: Primitives, ground: Ground | None,
                 pair_ray=None, pair_prim=None,
                 rng: np.random.Generator | None = None) -> Hits:
    """The nearest surface along each ray over the ground and the given (ray, primitive) pairs.

    Args:
      origin: [3]; dirs: [R, 3] unit directions.
      prims: the scene's P primitives.
      pair_ray, pair_prim: [K] int, the pairs to test; every pair when both are None.
      rng: when given, a ray passes through a porous primitive with its `porosity` probability;
        without it every primitive is solid (used for line-of-sight checks).
    """
    origin = np.asarray(origin, float)
    if pair_ray is None:
        pair_ray = np.repeat(np.arange(dirs.shape[0]), len(prims))
        pair_prim = np.tile(np.arange(len(prims)), dirs.shape[0])
    t = pair_distances(origin, dirs, prims, pair_ray, pair_prim)
    if rng is not None:
        porous = np.flatnonzero(prims.porosity[pair_prim] > 0)
        passes = rng.random(porous.size) < prims.porosity[pair_prim[porous]]
        t[porous[passes]] = np.inf
    distance = ground_distances(origin, dirs, ground)
    index = np.where(np.isfinite(distance), GROUND, NO_HIT)
    np.minimum.at(distance, pair_ray, t)
    won = np.isfinite(t) & (t == distance[pair_ray])
    index[pair_ray[won]] = pair_prim[won]
    return Hits(distance, index)


def surface_normals(points: np.ndarray, index: np.ndarray, prims: Primitives,
                    ground: Ground | None) -> np.ndarray:
    """[R, 3] unit outward normals at hit `points` [R, 3] on primitives `index` [R] (or GROUND)."""
    normals = np.zeros_like(points)
    if ground is not None:
        normals[index == GROUND] = ground.normal
    for kind in (ELLIPSOID, BOX, CAPSULE, CYLINDER):
        kinds = np.append(prims.kind, -1)[np.where(index >= 0, index, len(prims))]
        sel = np.flatnonzero(kinds == kind)
        if not sel.size:
            continue
        p, q = _take(prims, index[sel]), points[sel]
        if kind in (ELLIPSOID, BOX):
            local = _apply(np.swapaxes(p.rot, 1, 2), q - p.p0)
            if kind == ELLIPSOID:
                n_local = local / p.size ** 2
            else:
                scaled = np.abs(local) / p.size
                on_face = scaled == scaled.max(axis=-1, keepdims=True)
                n_local = np.where(on_face, np.sign(local), 0.0)
            n = _apply(p.rot, n_local)
        else:
            ba = p.p1 - p.p0
            s = _dot(q - p.p0, ba) / _dot(ba, ba)
            n = q - (p.p0 + np.clip(s, 0.0, 1.0)[:, None] * ba)
            if kind == CYLINDER:
                radial = np.linalg.norm(n, axis=-1)
                length = np.linalg.norm(ba, axis=-1)
                axial_gap = np.minimum(np.abs(s), np.abs(1 - s)) * length
                on_end = (p.size[:, 0] - radial) > axial_gap
                axis = ba / length[:, None] * np.where(s < 0.5, -1.0, 1.0)[:, None]
                n = np.where(on_end[:, None], axis, n)
        normals[sel] = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return normals
