"""The street around the sensor: sloped ground, road, curbs and sidewalks, buildings, vehicles,
poles, vegetation.

The road runs along x through the ego vehicle. Everything stands on the ground plane; sidewalks are
slabs raised by the curb height and tilted with the ground. Each placed thing leaves a footprint so
that later objects (people) do not overlap it.
"""

from __future__ import annotations

import dataclasses

import ml_collections
import numpy as np

from voxelkp_jax.synthetic.footprints import Footprints
from voxelkp_jax.synthetic.labels import tight_box
from voxelkp_jax.synthetic.primitives import Primitives, rot_z
from voxelkp_jax.synthetic.raycast import Ground

EXTENT = 85.0  # half length of the modelled street, beyond the 75 m sensor range
EGO_FOOTPRINT = (1.4, 0.0, 5.2, 2.3, 0.0)  # the ego vehicle, around the sensor


@dataclasses.dataclass(frozen=True)
class Vehicle:
    prims: Primitives
    box: np.ndarray  # [7]


@dataclasses.dataclass
class Street:
    """The static scene.

    Attributes:
      ground: the ground plane.
      road: (y_right, y_left) edges of the roadway; sidewalks lie beyond them.
      sidewalk_width: (right, left); curb_height: slab height (0 without curbs).
      background: primitives of unlabelled things (sidewalks, buildings, poles, plants, benches).
      vehicles: labelled vehicles.
      footprints: everything placed so far, for overlap tests.
      cross_streets: (x_low, x_high) spans kept free of buildings and parked cars.
    """

    ground: Ground
    road: tuple[float, float]
    sidewalk_width: tuple[float, float]
    curb_height: float
    background: list[Primitives]
    vehicles: list[Vehicle]
    footprints: Footprints
    cross_streets: list[tuple[float, float]]

    def crosses(self, x_low: float, x_high: float) -> bool:
        """Whether the span [x_low, x_high] meets a cross street."""
        return any(x_low < hi and lo < x_high for lo, hi in self.cross_streets)

    def surface_z(self, x: float, y: float) -> float:
        """Height of the walkable surface at (x, y): the ground, plus the curb on a sidewalk."""
        right, left = self.road
        on_right = right - self.sidewalk_width[0] <= y <= right
        on_left = left <= y <= left + self.sidewalk_width[1]
        return float(self.ground.z_at(x, y)) + (self.curb_height if on_right or on_left else 0.0)

    @property
    def walkable_y(self) -> tuple[float, float]:
        """(low, high) y of the strip where people can be: road and sidewalks."""
        return self.road[0] - self.sidewalk_width[0], self.road[1] + self.sidewalk_width[1]

    def is_walkable(self, x: float, y: float) -> bool:
        lo, hi = self.walkable_y
        return lo <= y <= hi and abs(x) < EXTENT


def _tilt(ground: Ground) -> np.ndarray:
    """Rotation that keeps x along the street and takes z onto the ground normal."""
    z = ground.normal
    x = np.array([1.0, 0.0, ground.slope_x])
    x -= np.dot(x, z) * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def build_street(config: ml_collections.ConfigDict, rng: np.random.Generator) -> Street:
    ground = Ground(0.0, *rng.uniform(-config.max_slope, config.max_slope, 2),
                    reflectivity=rng.uniform(0.06, 0.16))
    half = rng.uniform(4.0, 12.0)
    offset = rng.uniform(-0.4, 0.4) * (half - 1.8)
    street = Street(ground=ground, road=(-half - offset, half - offset),
                    sidewalk_width=tuple(rng.uniform(2.0, 5.0, 2)),
                    curb_height=rng.uniform(0.1, 0.2) if config.curbs else 0.0,
                    background=[], vehicles=[], footprints=Footprints(),
                    cross_streets=[])
    for _ in range(rng.integers(0, 3)):  # intersections open long views across the street
        x = rng.uniform(-60.0, 60.0)
        street.cross_streets.append((x, x + rng.uniform(12.0, 25.0)))
    street.footprints.add(EGO_FOOTPRINT)
    if config.curbs:
        _sidewalks(street, rng)
    if config.buildings:
        _buildings(street, rng)
    if config.vegetation:
        _trees(street, rng)
    if config.poles:
        _poles(street, rng)
    if config.vehicles:
        _vehicles(street, rng)
    return street


def _sides(street: Street):
    """(sign, curb line y, sidewalk width) for the right (-y) and left (+y) sides."""
    return ((-1.0, street.road[0], street.sidewalk_width[0]),
            (1.0, street.road[1], street.sidewalk_width[1]))


def _sidewalks(street: Street, rng) -> None:
    tilt = _tilt(street.ground)
    bury = 0.3
    for sign, curb, width in _sides(street):
        for x0 in np.arange(-EXTENT, EXTENT, 20.0):
            xc, yc = x0 + 10.0, curb + sign * width / 2
            # The slab's top is the curb height above the ground; its lower part is buried.
            lift = tilt[:, 2] * (street.curb_height - bury) / 2
            centre = np.array([xc, yc, street.ground.z_at(xc, yc)]) + lift
            half = (10.0, width / 2, (street.curb_height + bury) / 2)
            street.background.append(Primitives.box(centre, half, tilt,
                                                    reflectivity=rng.uniform(0.15, 0.3)))


def _buildings(street: Street, rng) -> None:
    for sign, curb, width in _sides(street):
        if rng.random() < 0.15:  # an open side: park, parking lot or field
            continue
        x = -EXTENT
        while x < EXTENT:
            length = rng.uniform(6.0, 30.0)
            if rng.random() < 0.3:
                x += rng.uniform(2.0, 12.0)  # an alley or cross street
            depth, height = rng.uniform(8.0, 20.0), rng.uniform(3.5, 25.0)
            front = curb + sign * (width + rng.exponential(10.0))
            xc, yc = x + length / 2, front + sign * depth / 2
            base = street.ground.z_at(xc, yc) - 1.5
            top = street.ground.z_at(xc, yc) + height
            centre = (xc, yc, (base + top) / 2)
            half = (length / 2, depth / 2, (top - base) / 2)
            if street.crosses(x, x + length):
                x += length
                continue
            street.background.append(Primitives.box(centre, half,
                                                    reflectivity=rng.uniform(0.1, 0.5)))
            street.footprints.add((xc, yc, length, depth, 0.0))
            x += length


def _trees(street: Street, rng) -> None:
    for sign, curb, width in _sides(street):
        for x in np.arange(-EXTENT, EXTENT, rng.uniform(8.0, 20.0)):
            if rng.random() < 0.45:
                continue
            xy = np.array([x + rng.uniform(-2, 2), curb + sign * rng.uniform(0.6, 1.0)])
            trunk_r = rng.uniform(0.1, 0.25)
            if street.footprints.overlaps((*xy, 2 * trunk_r, 2 * trunk_r, 0.0), margin=0.3):
                continue
            z0 = street.ground.z_at(*xy) - 0.2
            trunk_h = rng.uniform(2.0, 4.0)
            canopy = rng.uniform([1.2, 1.2, 1.0], [3.5, 3.5, 3.0])
            crown = (*xy, z0 + trunk_h + canopy[2] * 0.8)
            leaves = dict(reflectivity=rng.uniform(0.3, 0.6), porosity=rng.uniform(0.3, 0.6))
            street.background += [
                Primitives.cylinder((*xy, z0), (*xy, z0 + trunk_h + 0.2), trunk_r, 0.3),
                Primitives.ellipsoid(crown, canopy, rot_z(rng.uniform(0, np.pi)), **leaves),
            ]
            street.footprints.add((*xy, 2 * trunk_r, 2 * trunk_r, 0.0))
        for x in rng.uniform(-EXTENT, EXTENT, rng.integers(0, 10)):
            xy = np.array([x, curb + sign * (width - rng.uniform(0.3, 0.8))])
            radii = rng.uniform([0.5, 0.4, 0.4], [2.5, 0.8, 1.0])
            if street.footprints.overlaps((*xy, 2 * radii[0], 2 * radii[1], 0.0)):
                continue
            centre = (*xy, street.ground.z_at(*xy) + 0.6 * radii[2])
            street.background.append(Primitives.ellipsoid(centre, radii, porosity=0.4,
                                                          reflectivity=rng.uniform(0.3, 0.6)))
            street.footprints.add((*xy, 2 * radii[0], 2 * radii[1], 0.0))


def _poles(street: Street, rng) -> None:
    for sign, curb, _width in _sides(street):
        for x in np.arange(-EXTENT + rng.uniform(0, 20), EXTENT, rng.uniform(15.0, 35.0)):
            xy = np.array([x, curb + sign * 0.4])
            if street.footprints.overlaps((*xy, 0.3, 0.3, 0.0), margin=0.2):
                continue
            z0 = street.ground.z_at(*xy) - 0.2
            if rng.random() < 0.6:  # street light with an arm over the road
                h = rng.uniform(6.0, 9.0)
                arm_end = np.array([*(xy + (0, -sign * 1.8)), z0 + h + 0.3])
                street.background += [
                    Primitives.cylinder((*xy, z0), (*xy, z0 + h + 0.5), rng.uniform(0.08, 0.14),
                                        0.35),
                    Primitives.capsule((*xy, z0 + h), arm_end, 0.05, 0.35),
                    Primitives.box(arm_end - (0, 0, 0.1), (0.3, 0.15, 0.08), reflectivity=0.5),
                ]
            else:  # sign post with a retro-reflective plate
                h = rng.uniform(2.2, 3.2)
                street.background += [
                    Primitives.cylinder((*xy, z0), (*xy, z0 + h), 0.04, 0.4),
                    Primitives.box((*xy, z0 + h - 0.2), (0.02, 0.3, 0.3),
                                   reflectivity=rng.uniform(1.0, 2.0)),
                ]
            street.footprints.add((*xy, 0.3, 0.3, 0.0))


VEHICLE_TYPES = {  # name: (length, width, height) ranges
    "car": ((3.9, 4.9), (1.7, 1.9), (1.35, 1.55)),
    "suv": ((4.4, 5.1), (1.85, 2.05), (1.65, 1.95)),
    "van": ((5.0, 6.2), (1.95, 2.15), (2.0, 2.6)),
    "truck": ((7.5, 12.0), (2.4, 2.6), (2.8, 3.6)),
}


def vehicle_primitives(kind: str, size: np.ndarray, rng) -> Primitives:
    """A vehicle in its own frame (x forward, ground at z = 0): body, cabin and wheels."""
    l, w, h = size
    paint = rng.uniform(0.05, 0.7)
    wheel_r = 0.33 if kind in ("car", "suv") else 0.45
    parts = []
    for x in (-0.33 * l, 0.33 * l):
        for y in (-0.5 * w + 0.15, 0.5 * w - 0.15):
            parts.append(Primitives.cylinder((x, y - 0.12, wheel_r), (x, y + 0.12, wheel_r),
                                             wheel_r, 0.05))
    if kind in ("car", "suv"):  # a body up to the window line and a narrower, shorter cabin
        parts.append(_slab(0.0, l, w, 0.25, 0.6 * h, paint))
        parts.append(_slab(-0.05 * l, 0.56 * l, 0.9 * w, 0.55 * h, h, 0.5 * paint + 0.05))
    else:
        parts.append(_slab(0.0, l, w, 0.35, h, paint))
    return Primitives.concat(parts)


def _slab(x: float, length: float, width: float, z0: float, z1: float, reflectivity) -> Primitives:
    """An axis-aligned box centred on (x, 0) from height z0 to z1."""
    return Primitives.box((x, 0.0, (z0 + z1) / 2), (length / 2, width / 2, (z1 - z0) / 2),
                          reflectivity=reflectivity)


def _vehicles(street: Street, rng) -> None:
    right, left = street.road
    lanes = np.arange(right + 1.75, left - 1.0, 3.5)
    parking = (right + 1.1, left - 1.1)
    for y_parked in parking:
        occupancy = rng.uniform(0.2, 0.7) if rng.random() < 0.75 else 0.0  # or no parking here
        x = -EXTENT + rng.uniform(0, 5)
        while x < EXTENT:
            kind = rng.choice(list(VEHICLE_TYPES), p=(0.6, 0.25, 0.1, 0.05))
            size = np.array([rng.uniform(*r) for r in VEHICLE_TYPES[kind]])
            if rng.random() < occupancy and not street.crosses(x, x + size[0]):
                _place_vehicle(street, kind, size, (x + size[0] / 2, y_parked + rng.normal(0, 0.1)),
                               rng.choice([0.0, np.pi]) + rng.normal(0, 0.03), rng)
            x += size[0] + rng.uniform(0.8, 4.0)
    for _ in range(rng.integers(0, 8)):
        kind = rng.choice(list(VEHICLE_TYPES), p=(0.55, 0.25, 0.1, 0.1))
        size = np.array([rng.uniform(*r) for r in VEHICLE_TYPES[kind]])
        y = rng.choice(lanes) + rng.normal(0, 0.2)
        heading = (0.0 if y < 0 or rng.random() < 0.5 else np.pi) + rng.normal(0, 0.05)
        _place_vehicle(street, kind, size, (rng.uniform(-70, 70), y), heading, rng)


def _place_vehicle(street: Street, kind, size, xy, heading, rng) -> None:
    rect = (*xy, size[0], size[1], heading)
    if street.footprints.overlaps(rect, margin=0.3):
        return
    rot = rot_z(heading)
    base = np.array([*xy, street.ground.z_at(*xy)])
    prims = vehicle_primitives(kind, size, rng).transformed(rot, base)
    street.vehicles.append(Vehicle(prims, tight_box(prims, heading)))
    street.footprints.add(rect)
