"""Snapping a surveyed tag along its normal onto the nearest wall of an occupancy map.

Pure geometry on the map's occupied cells; where the wall near the hit is straight, the tag is
also turned to face straight out of it (:func:`snap_to_wall`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.tags.pose import so3_exp

F64 = NDArray[np.float64]


@dataclass
class SnapResult:
    T_map_tag: F64
    correction_m: float  # signed move along the tag normal, + into the wall
    angle_rad: float  # rotation applied to make the normal perpendicular to the wall
    wall_direction_known: bool


def _rotation_between(a: F64, b: F64) -> F64:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    axis = np.cross(a, b)
    s = float(np.linalg.norm(axis))
    c = float(np.clip(np.dot(a, b), -1.0, 1.0))
    if s < 1e-12:
        return np.eye(3)  # parallel (antiparallel cannot happen: normals are < 90° apart)
    return so3_exp(axis / s * math.atan2(s, c))


def snap_to_wall(
    T_map_tag: F64, occ: Any, *, max_snap_m: float = 0.3, fit_radius_m: float = 0.3,
    max_angle_rad: float = math.radians(20.0),
) -> SnapResult | None:
    """Move a tag along its normal onto the nearest wall surface of an occupancy map.

    The wall surface is the boundary between a non-occupied and an occupied cell crossed by the
    line through the tag along its horizontal normal, the crossing nearest to the tag within
    ``max_snap_m``. Where the occupied cells bordering free space near that point line up
    (a straight wall, found by a principal-axis fit within ``fit_radius_m``), the crossing is
    taken on the fitted wall line and the tag is turned so that its normal is perpendicular to
    the wall (if that turn is below ``max_angle_rad``); at a corner or a curved wall the
    orientation is kept. ``None`` when the tag is not on a vertical surface or no wall is near.
    """
    T = np.asarray(T_map_tag, dtype=np.float64)
    R, p = T[:3, :3], T[:3, 3]
    face = -R[:, 2]
    h = float(np.hypot(face[0], face[1]))
    if h < 0.7:  # the tag is tilted more than ~45° from vertical: not hung on a wall
        return None
    n = face[:2] / h
    res = float(occ.resolution_m)
    step = res / 4.0
    us = np.arange(-max_snap_m, max_snap_m + 0.5 * step, step)

    def occupied(u: F64) -> NDArray[np.bool_]:
        xy = p[:2][None, :] - np.asarray(u, dtype=np.float64).reshape(-1)[:, None] * n
        c = occ.world_to_cell(xy)
        inside = occ.in_bounds(c)
        out = np.zeros(len(xy), dtype=bool)
        out[inside] = occ.occupied[c[inside, 1], c[inside, 0]]
        return out

    o = occupied(us)
    ks = np.flatnonzero(~o[:-1] & o[1:])
    if ks.size == 0:
        return None
    cands = []
    for k in ks:
        lo, hi = float(us[k]), float(us[k + 1])
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if occupied(np.array([mid]))[0]:
                hi = mid
            else:
                lo = mid
        cands.append(0.5 * (lo + hi))
    u_star = min(cands, key=abs)
    hit = p[:2] - u_star * n
    # Boundary edges near the hit: occupied cells with a free neighbour on the tag's side.
    theta = float(occ.origin[2])
    gx = np.array([math.cos(theta), math.sin(theta)])
    gy = np.array([-math.sin(theta), math.cos(theta)])
    occ_mask = occ.occupied
    free = ~occ_mask
    rows, cols = occ_mask.shape
    c0 = occ.world_to_cell(hit)
    rad = math.ceil(fit_radius_m / res) + 1
    r_lo, r_hi = max(int(c0[1]) - rad, 0), min(int(c0[1]) + rad + 1, rows)
    c_lo, c_hi = max(int(c0[0]) - rad, 0), min(int(c0[0]) + rad + 1, cols)
    pts: list[F64] = []
    for dc, dr, dirv in ((1, 0, gx), (-1, 0, -gx), (0, 1, gy), (0, -1, -gy)):
        if float(np.dot(dirv, n)) <= 0.3:
            continue
        rr, cc = np.mgrid[r_lo:r_hi, c_lo:c_hi]
        nr, nc = rr + dr, cc + dc
        ok = (nr >= 0) & (nr < rows) & (nc >= 0) & (nc < cols)
        sel = np.zeros_like(ok)
        sel[ok] = occ_mask[rr[ok], cc[ok]] & free[nr[ok], nc[ok]]
        if sel.any():
            centres = occ.cell_to_world(np.stack([cc[sel], rr[sel]], axis=-1))
            pts.append(centres + 0.5 * res * dirv)
    R_new = R
    known = False
    if pts:
        P = np.concatenate(pts)
        P = P[np.linalg.norm(P - hit, axis=1) <= fit_radius_m]
        if len(P) >= 3:
            centroid = P.mean(axis=0)
            evals, evecs = np.linalg.eigh(np.cov((P - centroid).T))
            spread = float(np.sqrt(max(evals[1], 0.0)))
            if spread > 0 and evals[0] <= (0.25 * res) ** 2 + 1e-3 * evals[1]:
                d = evecs[:, 1]
                n_wall = np.array([-d[1], d[0]])
                if float(np.dot(n_wall, n)) < 0:
                    n_wall = -n_wall
                ang = math.acos(float(np.clip(np.dot(n_wall, n), -1.0, 1.0)))
                along = float(np.dot(n, n_wall))
                if ang <= max_angle_rad and along > 1e-6:
                    # The crossing on the fitted wall line (not the cell staircase).
                    u_line = float(np.dot(p[:2] - centroid, n_wall)) / along
                    if abs(u_line - u_star) <= res:
                        u_star = u_line
                    z_new = -np.array([n_wall[0], n_wall[1], 0.0])
                    R_new = _rotation_between(R[:, 2], z_new) @ R
                    known = True
    out = T.copy()
    out[:3, :3] = R_new
    out[:2, 3] = p[:2] - u_star * n
    return SnapResult(out, float(u_star), float(geo.rotation_angle(R_new @ R.T)), known)
