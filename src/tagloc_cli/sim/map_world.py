"""A world from files: a map_server map, a tag map and a route, instead of a built-in world.

This is how a tag plan is checked (``tagloc plan-tags`` -> ``tagloc simulate --map --tags
--route`` -> ``replay --mode fused`` -> ``evaluate``). The map's occupied cells are the walls
the laser and the camera see (as exactly as for a built-in world: both ray-cast the grid), the
tag map's tags are drawn where it puts them, and the robot drives the route.

The route (any poses ``tagloc plan-tags`` reads) becomes a drivable path: the polyline is
simplified (Douglas-Peucker, ``tolerance_m``) and each corner rounded by the largest arc up to
``radius_m`` that fits its two segments, so the simulator's speed profile and kinematics apply
unchanged; the path stays within ``tolerance_m`` of the route's polyline except at the rounded
corners (an arc of radius r cuts a 90-degree corner by 0.41 r).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import SimError
from tagloc_cli.maps import OccupancyMap
from tagloc_cli.sim.trajectory import Path
from tagloc_cli.sim.worlds import Rect, World
from tagloc_cli.tagmap import TagMap

F64 = NDArray[np.float64]


def simplify(xy: F64, tolerance_m: float) -> F64:
    """Douglas-Peucker: the fewest of the points that keep the polyline within ``tolerance_m``."""
    keep = np.zeros(len(xy), bool)
    keep[0] = keep[-1] = True
    stack = [(0, len(xy) - 1)]
    while stack:
        a, b = stack.pop()
        if b <= a + 1:
            continue
        p, q = xy[a], xy[b]
        d = q - p
        n = float(np.hypot(*d))
        seg = xy[a + 1:b] - p
        if n < 1e-12:
            dist = np.hypot(seg[:, 0], seg[:, 1])
        else:
            dist = np.abs(d[0] * seg[:, 1] - d[1] * seg[:, 0]) / n
        i = int(np.argmax(dist))
        if dist[i] > tolerance_m:
            m = a + 1 + i
            keep[m] = True
            stack.extend([(a, m), (m, b)])
    return xy[keep]


def route_path(poses: F64, tolerance_m: float = 0.05, radius_m: float = 1.0) -> Path:
    """A drivable :class:`Path` along the route's positions (see the module docstring)."""
    from tagloc_cli.planning.route import moving_poses

    xy = moving_poses(np.asarray(poses, np.float64).reshape(-1, 3), 0.01)[:, :2]
    if len(xy) < 2:
        raise SimError("the route does not move; expected a route of positive length")
    pts = simplify(xy, tolerance_m)
    if len(pts) == 2:
        return Path.from_waypoints(pts, [])
    seg = np.diff(pts, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.abs(np.angle(np.exp(1j * np.diff(heading))))
    # Each corner may use at most half of each neighbouring segment for its arc's tangents.
    room = 0.5 * np.minimum(length[:-1], length[1:])
    tangent = np.tan(np.minimum(turn, np.pi - 1e-3) / 2)
    radii = np.minimum(radius_m, room / np.maximum(tangent, 1e-9))
    return Path.from_waypoints(pts, [float(r) * (1 - 1e-9) for r in radii])


@dataclass
class MapWorld(World):
    """A :class:`World` whose map, tags and path come from files, not rectangles."""

    tags_from_file: TagMap | None = None

    def tag_map(self) -> TagMap:
        if self.tags_from_file is None:
            return TagMap(family="tag36h11", default_size_m=0.2, frame_id="map", tags={})
        return self.tags_from_file


def world_from_files(occ: OccupancyMap, tagmap: TagMap | None, route_poses: F64, name: str,
                     wall_height_m: float = 2.5) -> MapWorld:
    """The world of map ``occ`` with ``tagmap``'s tags, driving ``route_poses``."""
    if occ.origin[2] != 0.0:
        # The camera renderer and the laser both ray-cast in the grid frame; a turned map
        # would need the world frame turned too (not needed by any map_server map seen yet).
        raise SimError(f"map {name!r}: origin yaw {occ.origin[2]:g} rad; the simulator needs "
                       "an axis-aligned map (origin yaw 0)")
    x0, x1, y0, y1 = occ.world_extent()
    path = route_path(route_poses)
    n_tags = 0 if tagmap is None else len(tagmap.tags)
    return MapWorld(
        name=name,
        description=f"map {name}, {n_tags} tags, a {path.length_m:.1f} m route",
        extent=Rect(x0, y0, x1, y1),
        free=[], solid=[], tags=[], path=path,
        wall_height_m=wall_height_m,
        stages=[("route", path.length_m)],
        resolution_m=occ.resolution_m,
        _map=occ,
        tags_from_file=tagmap,
    )


__all__ = ["MapWorld", "route_path", "simplify", "world_from_files"]
