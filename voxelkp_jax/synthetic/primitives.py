"""Solid primitives the procedural scenes are built from, held as one table of NumPy arrays.

Every primitive is one row: its kind, two points, an orientation, a size, the label slot it belongs
to and its surface properties. One table (rather than one per kind) keeps moving, joining and
culling trivial; the ray caster splits it by kind.

  ELLIPSOID: centre `p0`, axes = columns of `rot`, semi-axes `size`.
  BOX:       centre `p0`, axes = columns of `rot`, half extents `size`.
  CAPSULE:   segment `p0`-`p1`, radius `size[0]` (a cylinder with hemispherical ends).
  CYLINDER:  segment `p0`-`p1`, radius `size[0]`, flat ends.
"""

from __future__ import annotations

import dataclasses

import numpy as np

ELLIPSOID, BOX, CAPSULE, CYLINDER = range(4)
KIND_NAMES = ("ellipsoid", "box", "capsule", "cylinder")
BACKGROUND = -1  # owner of geometry that belongs to no labelled object


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Positive angles turn +z towards +x (a forward lean in the body frame)."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """Positive angles turn +x towards +y (a heading)."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclasses.dataclass(frozen=True)
class Primitives:
    """A table of P primitives.

    Attributes:
      kind: [P] int8, ELLIPSOID / BOX / CAPSULE / CYLINDER.
      p0, p1: [P, 3] float64, centre (p1 = p0) or segment end points.
      rot: [P, 3, 3] float64, orientation (identity for capsules and cylinders).
      size: [P, 3] float64, semi-axes, half extents, or (radius, 0, 0).
      owner: [P] int32, label slot of the object the primitive belongs to, or BACKGROUND.
      reflectivity: [P] float32, surface reflectivity (about 0.05 asphalt to 1+ retro-reflectors).
      porosity: [P] float32, probability that a ray passes through (vegetation), 0 for solids.
    """

    kind: np.ndarray
    p0: np.ndarray
    p1: np.ndarray
    rot: np.ndarray
    size: np.ndarray
    owner: np.ndarray
    reflectivity: np.ndarray
    porosity: np.ndarray

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    @classmethod
    def empty(cls) -> Primitives:
        return cls(np.zeros(0, np.int8), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)),
                   np.zeros((0, 3)), np.zeros(0, np.int32), np.zeros(0, np.float32),
                   np.zeros(0, np.float32))

    @classmethod
    def _one(cls, kind, p0, p1, rot, size, reflectivity, porosity) -> Primitives:
        if reflectivity < 0 or not 0 <= porosity < 1:
            raise ValueError("reflectivity must be >= 0 and porosity in [0, 1), "
                             f"got {reflectivity}, {porosity}")
        return cls(np.array([kind], np.int8), np.asarray(p0, float).reshape(1, 3),
                   np.asarray(p1, float).reshape(1, 3), np.asarray(rot, float).reshape(1, 3, 3),
                   np.asarray(size, float).reshape(1, 3), np.array([BACKGROUND], np.int32),
                   np.array([reflectivity], np.float32), np.array([porosity], np.float32))

    @classmethod
    def ellipsoid(cls, centre, radii, rot=None, reflectivity=0.3, porosity=0.0) -> Primitives:
        if np.any(np.asarray(radii) <= 0):
            raise ValueError(f"ellipsoid semi-axes must be positive, got {radii}")
        rot = np.eye(3) if rot is None else rot
        return cls._one(ELLIPSOID, centre, centre, rot, radii, reflectivity, porosity)

    @classmethod
    def box(cls, centre, half, rot=None, reflectivity=0.3, porosity=0.0) -> Primitives:
        if np.any(np.asarray(half) <= 0):
            raise ValueError(f"box half extents must be positive, got {half}")
        rot = np.eye(3) if rot is None else rot
        return cls._one(BOX, centre, centre, rot, half, reflectivity, porosity)

    @classmethod
    def capsule(cls, a, b, radius, reflectivity=0.3, porosity=0.0) -> Primitives:
        return cls._segment(CAPSULE, a, b, radius, reflectivity, porosity)

    @classmethod
    def cylinder(cls, a, b, radius, reflectivity=0.3, porosity=0.0) -> Primitives:
        return cls._segment(CYLINDER, a, b, radius, reflectivity, porosity)

    @classmethod
    def _segment(cls, kind, a, b, radius, reflectivity, porosity) -> Primitives:
        if radius <= 0 or np.allclose(a, b):
            raise ValueError(f"{KIND_NAMES[kind]} needs a positive radius and distinct end points")
        return cls._one(kind, a, b, np.eye(3), (radius, 0.0, 0.0), reflectivity, porosity)

    @classmethod
    def concat(cls, parts) -> Primitives:
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                      for f in dataclasses.fields(cls)})

    def with_owner(self, owner: int) -> Primitives:
        return dataclasses.replace(self, owner=np.full(len(self), owner, np.int32))

    def transformed(self, rot: np.ndarray, shift: np.ndarray) -> Primitives:
        """The primitives moved rigidly: x -> rot @ x + shift."""
        rot = np.asarray(rot, float)
        return dataclasses.replace(self, p0=self.p0 @ rot.T + shift, p1=self.p1 @ rot.T + shift,
                                   rot=rot @ self.rot)

    def half_extents_along(self, axes: np.ndarray) -> np.ndarray:
        """[P, 3] exact half widths of each primitive along the three unit `axes` (rows of [3, 3]).

        Measured about `centres()`; for segments, the end points' spread is added.
        """
        axes = np.asarray(axes, float)
        local = np.einsum("ij,pjk->pik", axes, self.rot)  # [P, 3 (axis), 3 (primitive axis)]
        ellipsoid = np.sqrt(np.sum((local * self.size[:, None, :]) ** 2, axis=-1))
        box = np.sum(np.abs(local) * self.size[:, None, :], axis=-1)
        seg = self.p1 - self.p0
        length = np.linalg.norm(seg, axis=-1, keepdims=True)
        u = seg @ axes.T / np.where(length > 0, length, 1.0)  # direction cosines with each axis
        radius = self.size[:, :1]
        spread = 0.5 * np.abs(seg @ axes.T)
        capsule = spread + radius
        cylinder = spread + radius * np.sqrt(np.clip(1.0 - u ** 2, 0.0, 1.0))
        kind = self.kind[:, None]
        return np.select([kind == ELLIPSOID, kind == BOX, kind == CAPSULE],
                         [ellipsoid, box, capsule],
                         cylinder)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """[P, N] bool: whether point n [N, 3] is inside (or on) primitive p (implicit form)."""
        points = np.asarray(points, float)
        rel = points[None, :, :] - self.p0[:, None, :]
        local = np.einsum("pji,pnj->pni", self.rot, rel)
        semi_axes = np.where(self.size > 0, self.size, 1.0)[:, None, :]
        ellipsoid = np.sum((local / semi_axes) ** 2, axis=-1) <= 1.0
        box = np.all(np.abs(local) <= self.size[:, None, :], axis=-1)
        seg = self.p1 - self.p0
        seg_len2 = np.maximum(np.sum(seg * seg, axis=-1), 1e-300)[:, None]
        s = np.einsum("pnj,pj->pn", rel, seg) / seg_len2
        radial = np.linalg.norm(rel - np.clip(s, 0.0, 1.0)[..., None] * seg[:, None, :], axis=-1)
        r = self.size[:, :1]
        capsule = radial <= r
        axis_dist = np.linalg.norm(rel - s[..., None] * seg[:, None, :], axis=-1)
        cylinder = (axis_dist <= r) & (s >= 0) & (s <= 1)
        kind = self.kind[:, None]
        return np.select([kind == ELLIPSOID, kind == BOX, kind == CAPSULE],
                         [ellipsoid, box, capsule], cylinder)

    def centres(self) -> np.ndarray:
        """[P, 3] centre of each primitive (segment mid-points)."""
        return 0.5 * (self.p0 + self.p1)

    def bounding_spheres(self) -> tuple[np.ndarray, np.ndarray]:
        """(centres [P, 3], radii [P]) of spheres that contain each primitive."""
        half_len = 0.5 * np.linalg.norm(self.p1 - self.p0, axis=-1)
        r = self.size[:, 0]
        radius = np.select(
            [self.kind == ELLIPSOID, self.kind == BOX, self.kind == CAPSULE],
            [self.size.max(axis=-1), np.linalg.norm(self.size, axis=-1), half_len + r],
            np.hypot(half_len, r))
        return self.centres(), radius
