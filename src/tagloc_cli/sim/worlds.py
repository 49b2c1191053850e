"""The simulated worlds: vector geometry rasterized into a map_server grid, tags, a path.

A world is described by *free* rectangles (the floor the robot can reach: rooms, corridors,
door openings) and *solid* rectangles (clutter, pillars). Rasterizing marks the free cells,
then grows walls of ``wall_thickness_m`` around them (every non-free cell within that distance
of a free cell is occupied), then stamps the solids. Everything else is unknown, as in a map
made by SLAM. All coordinates are multiples of the 0.05 m resolution, so wall faces fall on
cell edges and tags hung on a rectangle's edge sit exactly on the wall the laser sees.

Worlds (``WORLDS``):

- ``corridor``: the paper's case (Fig. 4). A featureless 40 m x 2 m corridor along +x with an
  L-turn to the left at its end into a second 2 m x 15 m corridor. AprilTags on the left wall
  and on the end wall of the first corridor, none in the second.
- ``symmetric``: a square loop of four identical corridors around a block, with an identical
  room off each side: 4-fold rotationally symmetric, so laser-only global localization is
  ambiguous. A few tags on the inner block break the symmetry. Kidnapping turns the robot by
  180 degrees about the centre, to a place that looks exactly the same to the laser.
- ``office``: a corridor with seven rooms, doors and furniture: laser-only AMCL does well here
  (the control case).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import SimError
from tagloc_cli.maps import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from tagloc_cli.sim.trajectory import Path
from tagloc_cli.tagmap import TagMap, TagPose, wall_tag_orientation

RESOLUTION_M = 0.05


@dataclass(frozen=True)
class Rect:
    x0: float
    y0: float
    x1: float
    y1: float

    def rotated90(self, k: int = 1) -> Rect:
        """This rectangle turned by k * 90 degrees about the origin."""
        r = self
        for _ in range(k % 4):
            r = Rect(-r.y1, r.x0, -r.y0, r.x1)
        return r


@dataclass(frozen=True)
class WallTag:
    """A tag hung flat on a wall: centre of its black square on the wall surface."""

    tag_id: int
    size_m: float
    x_m: float
    y_m: float
    z_m: float
    normal_yaw_rad: float  # the direction the wall surface (and the printed tag) faces

    def rotated90(self, k: int, new_id: int) -> WallTag:
        a = k * np.pi / 2
        c, s = np.cos(a), np.sin(a)
        return WallTag(new_id, self.size_m, float(np.round(c * self.x_m - s * self.y_m, 9)),
                       float(np.round(s * self.x_m + c * self.y_m, 9)), self.z_m,
                       float(np.arctan2(np.sin(self.normal_yaw_rad + a),
                                        np.cos(self.normal_yaw_rad + a))))


@dataclass
class World:
    name: str
    description: str
    extent: Rect  # the map's area
    free: list[Rect]
    solid: list[Rect]
    tags: list[WallTag]
    path: Path
    wall_thickness_m: float = 0.2
    wall_height_m: float = 2.5
    # Rigid transform (x, y, yaw) applied to the robot when it is kidnapped; None: no kidnap.
    kidnap_transform: tuple[float, float, float] | None = None
    # Named stages along the path: (name, arc length where the stage ends).
    stages: list[tuple[str, float]] = field(default_factory=list)
    resolution_m: float = RESOLUTION_M
    _map: OccupancyMap | None = field(default=None, repr=False)

    def occupancy_map(self) -> OccupancyMap:
        if self._map is None:
            self._map = rasterize(self)
        return self._map

    def tag_map(self) -> TagMap:
        tags = {}
        for t in self.tags:
            tags[t.tag_id] = TagPose(
                id=t.tag_id,
                size_m=t.size_m,
                position_m=np.array([t.x_m, t.y_m, t.z_m]),
                orientation_xyzw=wall_tag_orientation(t.normal_yaw_rad),
            )
        sizes = sorted({t.size_m for t in self.tags})
        default = sizes[0] if sizes else 0.2
        return TagMap(family="tag36h11", default_size_m=default, frame_id="map", tags=tags)

    def stage_at(self, s_m: float) -> str:
        for name, end in self.stages:
            if s_m <= end:
                return name
        return self.stages[-1][0] if self.stages else "all"


def _cells(m: OccupancyMap, r: Rect) -> tuple[slice, slice]:
    """Row and column slices of the cells a rectangle covers (its corners on cell edges)."""
    g0 = m.world_to_grid(np.array([r.x0, r.y0]))
    g1 = m.world_to_grid(np.array([r.x1, r.y1]))
    c0, c1 = sorted((int(np.rint(g0[0])), int(np.rint(g1[0]))))
    r0, r1 = sorted((int(np.rint(g0[1])), int(np.rint(g1[1]))))
    return slice(max(r0, 0), max(r1, 0)), slice(max(c0, 0), max(c1, 0))


def rasterize(world: World) -> OccupancyMap:
    res = world.resolution_m
    e = world.extent
    cols = int(np.rint((e.x1 - e.x0) / res))
    rows = int(np.rint((e.y1 - e.y0) / res))
    grid = np.full((rows, cols), UNKNOWN, dtype=np.int8)
    m = OccupancyMap(grid=grid, resolution_m=res, origin=np.array([e.x0, e.y0, 0.0]))
    free = np.zeros((rows, cols), dtype=np.uint8)
    for r in world.free:
        rs, cs = _cells(m, r)
        free[rs, cs] = 1
    k = int(np.rint(world.wall_thickness_m / res))
    grown = cv2.dilate(free, np.ones((2 * k + 1, 2 * k + 1), np.uint8))
    grid[grown.astype(bool)] = OCCUPIED
    grid[free.astype(bool)] = FREE
    for r in world.solid:
        rs, cs = _cells(m, r)
        grid[rs, cs] = OCCUPIED
    return OccupancyMap(grid=grid, resolution_m=res, origin=np.array([e.x0, e.y0, 0.0]))


# --------------------------------------------------------------------------- corridor

# Corridor layout (metres). Kept as constants so the README and the tests can quote them.
CORRIDOR_LENGTH_M = 40.0
CORRIDOR_WIDTH_M = 2.0
CORRIDOR2_LENGTH_M = 15.0
CORRIDOR_TAG_SIZE_M = 0.2
CORRIDOR_END_TAG_SIZE_M = 0.25
CORRIDOR_TAG_HEIGHT_M = 0.8
CORRIDOR_TAG_SPACING_M = 3.0
CORRIDOR_TAG_FIRST_X_M = 8.0


def corridor() -> World:
    L, W, L2 = CORRIDOR_LENGTH_M, CORRIDOR_WIDTH_M, CORRIDOR2_LENGTH_M
    h = W / 2
    free = [Rect(0.0, -h, L, h), Rect(L - W, h - 0.05, L, h + L2)]
    tags: list[WallTag] = []
    tid = 0
    x = CORRIDOR_TAG_FIRST_X_M
    # Left wall (y = +h, facing -y), stopping short of the opening of the second corridor.
    while x <= L - W - 1.0:
        tags.append(WallTag(tid, CORRIDOR_TAG_SIZE_M, x, h, CORRIDOR_TAG_HEIGHT_M, -np.pi / 2))
        tid += 1
        x += CORRIDOR_TAG_SPACING_M
    # End wall (x = L, facing -x): two tags either side of the corridor's centre line.
    for y in (-0.45, 0.45):
        tags.append(WallTag(tid, CORRIDOR_END_TAG_SIZE_M, L, y, CORRIDOR_TAG_HEIGHT_M, np.pi))
        tid += 1
    turn_x = L - h
    radius = 1.0
    path = Path.from_waypoints([(6.0, 0.0), (turn_x, 0.0), (turn_x, 6.0)], radius)
    turn_start = (turn_x - radius) - 6.0
    stages = [("stage1_tags", turn_start), ("turn", turn_start + np.pi / 2 * radius),
              ("stage2_no_tags", path.length_m)]
    return World(
        name="corridor",
        description=(f"{L:g} m x {W:g} m featureless corridor, L-turn left into a "
                     f"{L2:g} m corridor; tags before the turn only (paper Fig. 4)"),
        extent=Rect(-1.0, -h - 1.0, L + 1.0, h + L2 + 1.0),
        free=free,
        solid=[],
        tags=tags,
        path=path,
        stages=stages,
    )


# --------------------------------------------------------------------------- symmetric


def symmetric() -> World:
    """A loop of four identical corridors and four identical rooms (4-fold symmetric)."""
    south = [
        Rect(-10.0, -10.0, 10.0, -8.0),   # ring corridor, south side
        Rect(-2.0, -13.2, 2.0, -10.2),    # room off the south side
        Rect(-0.5, -10.2, 0.5, -10.0),    # its door
    ]
    solid_south = [
        Rect(-1.6, -12.9, -0.4, -12.3),   # a cabinet in the room
        Rect(0.9, -12.0, 1.7, -11.2),     # a table
        Rect(-3.0, -8.4, -2.6, -8.0),     # a column against the inner block's face
        Rect(5.0, -10.0, 5.4, -9.6),      # a column against the outer wall
    ]
    free = [r.rotated90(k) for k in range(4) for r in south]
    solid = [r.rotated90(k) for k in range(4) for r in solid_south]
    # The tags break the symmetry: three on the inner block's south face, one on its east face,
    # one on its north face, none on the west face; different positions along each face.
    z = 0.8
    tags = [
        WallTag(0, 0.2, -5.0, -8.0, z, -np.pi / 2),
        WallTag(1, 0.2, 1.0, -8.0, z, -np.pi / 2),
        WallTag(2, 0.2, 6.0, -8.0, z, -np.pi / 2),
        WallTag(3, 0.2, 8.0, -2.0, z, 0.0),
        WallTag(4, 0.2, 4.0, 8.0, z, np.pi / 2),
    ]
    # Counter-clockwise along the ring's centre line, starting on the south side.
    c = 9.0
    pts = [(-6.0, -c), (c, -c), (c, c), (-c, c), (-c, -c), (0.0, -c), (c, -c), (c, c)]
    path = Path.from_waypoints(pts, 1.0)
    return World(
        name="symmetric",
        description="4-fold symmetric loop of corridors with identical rooms; 5 tags",
        extent=Rect(-15.0, -15.0, 15.0, 15.0),
        free=free,
        solid=solid,
        tags=tags,
        path=path,
        kidnap_transform=(0.0, 0.0, np.pi),
        stages=[("loop", path.length_m)],
    )


# --------------------------------------------------------------------------- office


def office() -> World:
    """A corridor with rooms on both sides, doors, desks and cabinets (the control case)."""
    free = [
        Rect(0.0, 7.0, 24.0, 9.0),  # corridor
        # south rooms (y 0 .. 6.9) and their doors in the corridor's south wall
        Rect(0.0, 0.0, 5.9, 6.9), Rect(3.5, 6.9, 4.5, 7.0),
        Rect(6.0, 0.0, 11.9, 6.9), Rect(6.6, 6.9, 7.6, 7.0),
        Rect(12.0, 0.0, 17.9, 6.9), Rect(15.5, 6.9, 16.5, 7.0),
        Rect(18.0, 0.0, 24.0, 6.9), Rect(19.0, 6.9, 20.0, 7.0),
        # north rooms (y 9.1 .. 16) and their doors
        Rect(0.0, 9.1, 7.9, 16.0), Rect(1.5, 9.0, 2.5, 9.1),
        Rect(8.0, 9.1, 15.9, 16.0), Rect(12.0, 9.0, 13.0, 9.1),
        Rect(16.0, 9.1, 24.0, 16.0), Rect(20.0, 9.0, 21.0, 9.1),
    ]
    solid = [
        # room N2 (the robot drives a loop in it): a desk block inside the loop, furniture
        Rect(10.3, 11.8, 11.7, 13.2),
        Rect(8.0, 15.2, 9.2, 16.0), Rect(13.6, 15.2, 15.6, 16.0), Rect(14.9, 9.6, 15.9, 10.8),
        Rect(8.0, 9.1, 8.6, 10.3),
        # other rooms: desks, cabinets, a sofa
        Rect(1.0, 1.0, 2.6, 1.8), Rect(3.5, 4.0, 5.1, 4.8), Rect(0.0, 5.5, 0.6, 6.9),
        Rect(7.0, 1.5, 8.6, 2.3), Rect(9.5, 3.5, 11.9, 4.1), Rect(6.0, 5.0, 6.6, 6.2),
        Rect(13.0, 1.0, 14.6, 1.8), Rect(16.0, 2.5, 17.6, 3.3), Rect(12.0, 5.8, 13.8, 6.9),
        Rect(19.0, 1.0, 22.0, 1.8), Rect(23.2, 3.0, 24.0, 5.0),
        Rect(1.0, 12.0, 2.6, 12.8), Rect(4.5, 14.0, 6.1, 14.8), Rect(6.9, 9.1, 7.9, 10.1),
        Rect(17.0, 13.0, 19.4, 13.8), Rect(22.0, 10.0, 24.0, 10.6), Rect(21.0, 15.2, 22.6, 16.0),
        # a column and a cabinet in the corridor, against its walls
        Rect(5.0, 8.6, 5.4, 9.0), Rect(17.5, 7.0, 18.7, 7.35),
    ]
    z = 0.8
    tags = [
        WallTag(0, 0.2, 9.0, 9.0, z, -np.pi / 2),     # corridor, north wall
        WallTag(1, 0.2, 15.0, 9.0, z, -np.pi / 2),
        WallTag(2, 0.2, 24.0, 8.0, z, np.pi),         # corridor end wall
        WallTag(3, 0.2, 8.0, 13.0, z, 0.0),           # room N2, west wall
        WallTag(4, 0.2, 12.0, 16.0, z, -np.pi / 2),   # room N2, north wall
        WallTag(5, 0.2, 15.9, 13.0, z, np.pi),        # room N2, east wall
    ]
    pts = [(1.5, 8.0), (12.5, 8.0), (12.5, 14.2), (9.5, 14.2), (9.5, 10.9), (12.5, 10.9),
           (12.5, 8.0), (21.5, 8.0)]
    path = Path.from_waypoints(pts, [0.8, 0.8, 0.8, 0.8, 0.8, 0.8])
    return World(
        name="office",
        description="office floor: corridor, 7 rooms with doors, furniture; 6 tags",
        extent=Rect(-1.0, -1.0, 25.0, 17.0),
        free=free,
        solid=solid,
        tags=tags,
        path=path,
        wall_thickness_m=0.2,
        stages=[("office", path.length_m)],
    )


WORLDS: dict[str, Callable[[], World]] = {
    "corridor": corridor,
    "symmetric": symmetric,
    "office": office,
}


def get_world(name: str) -> World:
    if name not in WORLDS:
        raise SimError(f"unknown world {name!r}; known worlds: {sorted(WORLDS)}")
    return WORLDS[name]()


def path_clearance_m(world: World, step_m: float = 0.05) -> NDArray[np.float64]:
    """Distance from points along the path to the nearest obstacle cell centre."""
    s = np.arange(0.0, world.path.length_m, step_m)
    poses = world.path.pose_at(s)
    return world.occupancy_map().distance_at(poses[:, :2], 10.0).astype(np.float64)
