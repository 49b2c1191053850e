"""Where a tag could hang, and from which route poses the camera would see it.

**Candidates** are wall faces: an occupied cell next to a free cell, the tag's centre on the
shared cell edge, its printed side facing the free cell (so faces are axis-aligned in the grid;
on a diagonal wall the stair steps' normals are off by up to 45 degrees, which the incidence rule
then judges). The wall must be flat over the tag's width (the face continues that far on both
sides), and candidates are thinned to one per ``spacing_m`` along each wall.

**Visibility** of a candidate from a route pose (documented rule):

- inside the camera's horizontal and vertical field of view, the tag's whole square included
  (pinhole from width and horizontal FOV; the mount's yaw and pitch, ROS pitch: positive looks
  down);
- the angle between the tag's normal and the line of sight at most ``max_incidence_deg``;
- the black square at least ``min_px`` pixels across after foreshortening:
  ``f * size * cos(incidence) / range >= min_px`` (head-on: up to ``f * size / min_px``);
- the line of sight not blocked: a ray cast on the map from the camera reaches the tag's face.

**A fix's error** from a tag at range ``d``: ``sqrt(placement^2 + (sqrt(2) sigma_px d^2 /
(f size))^2)``: the range error of a square of ``f size / d`` pixels whose corners have
``sigma_px`` noise, floored by the tag's placement error.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.maps import OccupancyMap
from tagloc_cli.planning.sensors import CameraGeometry, TagSpec
from tagloc_cli.sim.raycast import GridRaycaster

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Candidates:
    xy: F64  # (C, 2) tag centres on the wall surface, map frame
    normal_yaw_rad: F64  # (C,) the direction the printed side faces


# (column step, row step) to the free neighbour, and the normal's grid angle
_DIRS = ((1, 0, 0.0), (-1, 0, np.pi), (0, 1, np.pi / 2), (0, -1, -np.pi / 2))


def wall_candidates(occ: OccupancyMap, tag: TagSpec, spacing_m: float,
                    near_xy: F64 | None = None, reach_m: float = np.inf) -> Candidates:
    """Wall faces a tag of ``tag.size_m`` fits on, one per ``spacing_m`` along each wall; only
    those within ``reach_m`` of a point of ``near_xy`` when given."""
    occupied = occ.occupied
    free = occ.free
    res = occ.resolution_m
    half = max(int(np.ceil(0.5 * tag.size_m / res - 1e-9)), 0)
    every = max(int(np.rint(spacing_m / res)), 1)
    rows, cols = occupied.shape
    pts: list[F64] = []
    yaws: list[F64] = []
    for dc, dr, ang in _DIRS:
        face = np.zeros_like(occupied)
        # face[r, c]: cell (r, c) is occupied and its neighbour (r + dr, c + dc) is free
        r0, r1 = max(0, -dr), rows - max(0, dr)
        c0, c1 = max(0, -dc), cols - max(0, dc)
        face[r0:r1, c0:c1] = occupied[r0:r1, c0:c1] & free[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
        if half:
            # Flat over the tag's width: the face runs on for `half` cells both ways.
            k = np.ones((2 * half + 1, 1) if dc else (1, 2 * half + 1), np.uint8)
            face = cv2.erode(face.astype(np.uint8), k, borderValue=0).astype(bool)
        rr, cc = np.nonzero(face)
        along = rr if dc else cc
        keep = along % every == 0
        rr, cc = rr[keep], cc[keep]
        centre = occ.cell_to_world(np.stack([cc, rr], axis=-1).astype(np.float64))
        # The face is half a cell from the centre towards the free neighbour.
        g = np.array([dc, dr], np.float64) * 0.5 * res
        c, s = np.cos(occ.origin[2]), np.sin(occ.origin[2])
        pts.append(centre + np.array([c * g[0] - s * g[1], s * g[0] + c * g[1]]))
        yaws.append(np.full(len(rr), geo.wrap_angle(ang + occ.origin[2])))
    xy = np.concatenate(pts) if pts else np.zeros((0, 2))
    yaw = np.concatenate(yaws) if yaws else np.zeros(0)
    if near_xy is not None and len(xy) and np.isfinite(reach_m):
        keep = np.zeros(len(xy), bool)
        for i in range(0, len(near_xy), 256):
            d = np.hypot(*(xy[:, None, :] - near_xy[None, i:i + 256, :]).transpose(2, 0, 1))
            keep |= d.min(axis=1) <= reach_m
        xy, yaw = xy[keep], yaw[keep]
    return Candidates(np.ascontiguousarray(xy), yaw)


def camera_poses(poses: F64, camera: CameraGeometry) -> F64:
    """The camera's planar pose ``(N, 3)`` at each robot pose."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    x = poses[:, 0] + c * camera.mount_x_m - s * camera.mount_y_m
    y = poses[:, 1] + s * camera.mount_x_m + c * camera.mount_y_m
    return np.column_stack([x, y, poses[:, 2] + np.deg2rad(camera.mount_yaw_deg)])


def fix_sigma_m(range_m: F64, camera: CameraGeometry, tag: TagSpec) -> F64:
    depth = np.sqrt(2.0) * tag.corner_sigma_px * range_m ** 2 / (camera.f_px * tag.size_m)
    return np.sqrt(tag.placement_sigma_m ** 2 + depth ** 2)


def visibility(occ: OccupancyMap, poses: F64, cands: Candidates, camera: CameraGeometry,
               tag: TagSpec, caster: GridRaycaster | None = None) -> tuple[NDArray[np.bool_], F64]:
    """Which candidates each route pose sees ``(N, C)`` and at what 3-D range ``(N, C)``."""
    rc = caster if caster is not None else GridRaycaster(occ)
    cam = camera_poses(poses, camera)
    n, m = len(poses), len(cands.xy)
    vis = np.zeros((n, m), bool)
    rng = np.full((n, m), np.inf)
    if m == 0:
        return vis, rng
    nrm = np.stack([np.cos(cands.normal_yaw_rad), np.sin(cands.normal_yaw_rad)], -1)
    dz = tag.height_m - camera.mount_z_m
    half_h = 0.5 * np.deg2rad(camera.hfov_deg)
    half_v = 0.5 * camera.vfov_rad
    pitch = np.deg2rad(camera.mount_pitch_deg)
    cos_max = np.cos(np.deg2rad(tag.max_incidence_deg))
    f = camera.f_px
    for k in range(n):
        v = cands.xy - cam[k, :2]
        dh = np.hypot(v[:, 0], v[:, 1])
        r3 = np.hypot(dh, dz)
        cos_inc = -(nrm[:, 0] * v[:, 0] + nrm[:, 1] * v[:, 1]) / np.maximum(r3, 1e-9)
        ang_half = np.arctan2(0.5 * tag.size_m, np.maximum(dh, 1e-9))
        bearing = geo.wrap_angle(np.arctan2(v[:, 1], v[:, 0]) - cam[k, 2])
        # Elevation above the optical axis; ROS pitch > 0 tilts the axis down.
        elev = np.arctan2(dz, dh) + pitch
        ok = ((cos_inc >= cos_max) & (np.abs(bearing) + ang_half <= half_h)
              & (np.abs(elev) + ang_half <= half_v)
              & (f * tag.size_m * cos_inc >= tag.min_px * r3))
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            continue
        ang = np.arctan2(v[idx, 1], v[idx, 0])
        hit, _ = rc.cast(cam[k, :2], ang, float(dh[idx].max()) + 2 * occ.resolution_m)
        # The ray meets the wall at the tag's face (or a hair before, on a corner's edge).
        clear = hit >= dh[idx] - 0.75 * occ.resolution_m
        vis[k, idx[clear]] = True
        rng[k, idx[clear]] = r3[idx[clear]]
    return vis, rng


__all__ = ["Candidates", "camera_poses", "fix_sigma_m", "visibility", "wall_candidates"]
