"""Exact ray casting on an occupancy grid, vectorized over rays.

A ray that starts in free space first meets an obstacle where it crosses a cell edge between a
non-occupied and an occupied cell. Those edges are extracted once from the grid and merged into
long axis-aligned segments (a 40 m corridor wall is one segment, not 800 cell faces). A cast
then intersects all rays with the segments near the origin at once: the result is the exact
distance a per-cell DDA walk would find, without a Python loop over cells.

Coordinates inside are grid coordinates in metres (the map frame with the origin pose removed),
so maps with a rotated origin work too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli.maps import OccupancyMap

F64 = NDArray[np.float64]


def _runs(mask: NDArray[np.bool_]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Runs of True along axis 1 of a 2-D mask: (line index, start, end exclusive)."""
    m = mask.astype(np.int8)
    pad = np.zeros((m.shape[0], 1), np.int8)
    d = np.diff(np.concatenate([pad, m, pad], axis=1), axis=1)
    line_s, start = np.nonzero(d == 1)
    line_e, end = np.nonzero(d == -1)
    # np.nonzero is row-major, so starts and ends pair up in order within each line.
    assert np.array_equal(line_s, line_e)
    return line_s.astype(np.int64), start.astype(np.int64), end.astype(np.int64)


@dataclass
class Segments:
    """Axis-aligned obstacle faces, grid metres. ``fixed`` is the constant coordinate."""

    fixed: F64  # y of horizontal faces / x of vertical faces
    lo: F64  # start of the span along the other axis
    hi: F64  # end of the span
    normal_sign: NDArray[np.int8]  # +1: the free side is towards +axis, -1: towards -axis


def _segments(parts: list[tuple[NDArray[Any], ...]]) -> Segments:
    """The faces of several masks as one Segments (each field concatenated)."""
    return Segments(
        np.concatenate([q[0] for q in parts]).astype(np.float64, copy=False),
        np.concatenate([q[1] for q in parts]).astype(np.float64, copy=False),
        np.concatenate([q[2] for q in parts]).astype(np.float64, copy=False),
        np.concatenate([q[3] for q in parts]).astype(np.int8, copy=False),
    )


class GridRaycaster:
    """Cast rays on an :class:`OccupancyMap`; obstacles are cells with value 100."""

    def __init__(self, occ_map: OccupancyMap) -> None:
        self.map = occ_map
        res = occ_map.resolution_m
        occ = occ_map.occupied
        rows, cols = occ.shape
        # Pad with non-obstacle so faces on the map border exist too (rays never leave a
        # closed world, but an open one must not crash).
        p = np.zeros((rows + 2, cols + 2), dtype=bool)
        p[1:-1, 1:-1] = occ
        # Horizontal faces: between grid rows r-1 and r (padded rows r and r+1), at y = r*res.
        below, above = p[:-1, 1:-1], p[1:, 1:-1]
        h_up = above & ~below  # obstacle above, free below: face looks down (-y)
        h_dn = below & ~above  # obstacle below, free above: face looks up (+y)
        # Vertical faces: between grid cols c-1 and c, at x = c*res.
        left, right = p[1:-1, :-1], p[1:-1, 1:]
        v_rt = right & ~left  # obstacle right, free left: face looks -x
        v_lt = left & ~right  # face looks +x
        h_parts: list[tuple[NDArray[Any], ...]] = []
        for mask, sign in ((h_up, -1), (h_dn, 1)):
            line, a, b = _runs(mask)
            h_parts.append((line * res, a * res, b * res, np.full(line.shape, sign, np.int8)))
        v_parts: list[tuple[NDArray[Any], ...]] = []
        for mask, sign in ((v_rt, -1), (v_lt, 1)):
            line, a, b = _runs(mask.T)
            v_parts.append((line * res, a * res, b * res, np.full(line.shape, sign, np.int8)))
        self.h = _segments(h_parts)
        self.v = _segments(v_parts)
        self._c = float(np.cos(occ_map.origin[2]))
        self._s = float(np.sin(occ_map.origin[2]))

    @property
    def n_segments(self) -> int:
        return int(self.h.fixed.size + self.v.fixed.size)

    def to_grid(self, xy: ArrayLike, angle_rad: ArrayLike) -> tuple[F64, F64]:
        """World point ``(2,)`` and ray angles to grid-metre point and grid angles."""
        p = np.asarray(xy, dtype=np.float64)
        o = self.map.origin
        dx, dy = p[0] - o[0], p[1] - o[1]
        g = np.array([self._c * dx + self._s * dy, -self._s * dx + self._c * dy])
        return g, np.asarray(angle_rad, dtype=np.float64) - o[2]

    def cast(
        self, origin_xy: ArrayLike, angles_rad: ArrayLike, max_range_m: float
    ) -> tuple[F64, NDArray[np.int8]]:
        """Distance along each ray (world angles) to the first obstacle face, and the face kind.

        Rays that meet nothing within ``max_range_m`` get ``inf``. The face kind is 0 for a
        face of constant x (a wall running along y), 1 for constant y, -1 for no hit.
        """
        g, ang = self.to_grid(origin_xy, angles_rad)
        ox, oy = float(g[0]), float(g[1])
        ang = np.atleast_1d(ang).astype(np.float64)
        dx = np.cos(ang)
        dy = np.sin(ang)
        r = float(max_range_m)
        best = np.full(ang.shape, np.inf)
        kind = np.full(ang.shape, -1, dtype=np.int8)
        for seg, horizontal in ((self.h, True), (self.v, False)):
            if seg.fixed.size == 0:
                continue
            if horizontal:
                o_fix, o_run, d_fix, d_run = oy, ox, dy, dx
            else:
                o_fix, o_run, d_fix, d_run = ox, oy, dx, dy
            # Only faces within reach, and only faces whose free side looks at the origin
            # (a ray from free space enters an obstacle through such a face).
            near = (
                (np.abs(seg.fixed - o_fix) <= r)
                & (seg.hi >= o_run - r)
                & (seg.lo <= o_run + r)
                & ((seg.fixed - o_fix) * seg.normal_sign <= 0)
            )
            if not near.any():
                continue
            fixed = seg.fixed[near]
            lo = seg.lo[near]
            hi = seg.hi[near]
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / d_fix
                t = (fixed[None, :] - o_fix) * inv[:, None]
                run = o_run + t * d_run[:, None]
            ok = (t >= 0) & (run >= lo[None, :]) & (run <= hi[None, :])
            t = np.where(ok, t, np.inf)
            tmin = t.min(axis=1)
            better = tmin < best
            best = np.where(better, tmin, best)
            kind = np.where(better, np.int8(1 if horizontal else 0), kind)
        far = best > r
        best[far] = np.inf
        kind[far] = -1
        return best, kind
