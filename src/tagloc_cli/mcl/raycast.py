"""Expected ranges for the beam model: nav2's ``map_calc_range`` (``map/map_range.c``), vectorized.

nav2 walks a Bresenham line cell by cell from the laser's cell towards the cell at ``max_range``
and stops at the first cell that is not free (occupied, unknown or off the map); the range is the
distance between the two cells' indices times the resolution, or ``max_range`` if none is hit.
Note nav2's loop checks one cell *past* the end cell too; we keep that.

This module returns exactly the same cells and ranges, but skips runs of cells it knows are free,
so a ray costs a few numpy passes instead of one per cell:

* The grid is cropped to the free cells' bounding box, padded with a ring of non-free cells, and
  stored in 8 orientations (flips and a transpose) so that every ray goes towards +major / +minor
  in one of them.
* For every cell of every orientation we precompute the *cone skip* for slopes in ``[0, 1/q]``
  (q in ``CONE_QS``): the smallest major step ``i >= 1`` at which the cone
  ``{(i, l): 0 <= l <= ceil(i / q)}`` ahead of the cell contains a non-free cell. A Bresenham
  line of slope ``m <= 1/q`` stays inside that cone (its minor offset after ``i`` steps is
  ``floor(i m)`` or ``ceil(i m)``), so it can jump that many steps at once. The cone obeys
  ``cone(c) = box(c) | cone(c + (q, 0)) | cone(c + (q, 1))``, one right-to-left sweep per field.
* A ray of slope ``m`` uses the narrowest cone with ``m <= 1/q``: per numpy pass it reads one
  byte and jumps; most rays finish in 2-4 passes. (A row-run skip that follows the ray within its
  current row was tried: 10 % fewer passes, each 50 % dearer.)

DEPARTURE (none in the result): the cell sequence and ranges equal nav2's; only the cell
convention differs, as everywhere in tagloc: a world point is in cell ``floor((x - origin) / res)``
(map_server's rule) while nav2_amcl's ``MAP_GXWX`` rounds, i.e. shifts the grid by half a cell.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.maps import OccupancyMap

CONE_QS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
# Fewer cones when the table would be too large (8 orientations x cells x one byte per cone).
COARSE_QS = ((1, 2, 4, 8, 16, 64, 256), (1, 4, 16, 64, 256), (1, 4, 16), (1,))
TABLE_BUDGET_BYTES = 128 * 2**20
_SETUP_CHUNK = 16384
_BLOCK_RAYS = 131072
_COMPACT = 0.5  # compact the active rays once this fraction has finished
_RAY_ARRAYS = ("base", "sn", "slope", "c", "kmax", "act", "k")
_CAP = 255  # skips are stored as uint8; a capped skip is still a valid (shorter) skip


def _row_run(nonfree: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Per cell: smallest i >= 1 with ``nonfree[y, x + i]`` (capped)."""
    w = nonfree.shape[1]
    big = w + _CAP + 1
    cols = np.arange(w)
    idx = np.where(nonfree, cols[None, :], big)
    suffix_min = np.minimum.accumulate(idx[:, ::-1], axis=1)[:, ::-1]
    nxt = np.full_like(suffix_min, big)
    nxt[:, :-1] = suffix_min[:, 1:]
    return np.minimum(nxt - cols[None, :], _CAP)


def _cone(nonfree: NDArray[np.bool_], run: NDArray[np.int64], q: int) -> NDArray[np.int64]:
    """Cone skip for slopes in [0, 1/q] towards +x (major) and +y (minor); 0 on non-free cells."""
    h, w = nonfree.shape
    far = _CAP + q  # "nothing within reach"; min() with _CAP at the end
    s = np.full((h + 1, w + q), far, dtype=np.int64)
    r = np.minimum(run, q + 1)
    r_next_row = np.vstack([r[1:], np.full((1, w), q + 1)])
    box = np.minimum(r, r_next_row)
    box = np.where(box <= q, box, far)
    # columns x .. x+q-1 only depend on columns >= x+q: sweep in blocks of q columns
    for x_end in range(w, 0, -q):
        x0 = max(0, x_end - q)
        a = s[:h, x0 + q:x_end + q]
        b = s[1:h + 1, x0 + q:x_end + q]
        s[:h, x0:x_end] = np.minimum(box[:, x0:x_end], np.minimum(a, b) + q)
    out = np.minimum(s[:h, :w], _CAP)
    out[nonfree] = 0
    return out


class RangeCaster:
    """Vectorized ``map_calc_range`` for one map; build once per map (see the benchmark notes).

    The table holds 8 bytes per cell and cone (at most TABLE_BUDGET_BYTES, fewer cones beyond).
    """

    def __init__(self, occ_map: OccupancyMap) -> None:
        self.resolution_m = float(occ_map.resolution_m)
        self._map = occ_map
        self._ws: dict[str, Any] = {}
        free = occ_map.free  # nav2: occ_state == -1 <=> value 0; anything else stops a ray
        rows, cols = np.nonzero(free)
        if rows.size == 0:
            # no free cell: every ray stops at once
            self._r0, self._c0, hp, wp = 0, 0, 3, 3
            nonfree = np.ones((3, 3), dtype=bool)
        else:
            self._r0, self._c0 = int(rows.min()) - 1, int(cols.min()) - 1
            hp = int(rows.max()) - self._r0 + 2
            wp = int(cols.max()) - self._c0 + 2
            nonfree = np.ones((hp, wp), dtype=bool)
            nonfree[rows - self._r0, cols - self._c0] = False
        self._hp, self._wp = hp, wp
        self._nonfree_flat = nonfree.ravel()
        qs: tuple[int, ...] = CONE_QS
        for cand in (CONE_QS, *COARSE_QS):
            qs = cand
            if 8 * hp * wp * len(cand) <= TABLE_BUDGET_BYTES:
                break
        self.cone_qs = qs
        # floor(log2(1 / slope)) (0..64) -> column of the narrowest usable cone
        lg2 = np.log2(np.array(qs, dtype=np.float64))
        cone_of_lg = np.array([int(np.flatnonzero(lg2 <= j)[-1]) for j in range(65)],
                              dtype=np.int64)
        # layout: [orientation][cone][row][col], one byte per cell: a ray reads consecutive
        # bytes along its row, and its cone is a fixed offset (cone index * plane)
        self._plane = hp * wp
        self._cone_offset_of_lg = cone_of_lg * self._plane
        self._nc = len(qs)
        tables = []
        self._offsets = np.zeros(8, dtype=np.int64)
        self._row_stride = np.zeros(8, dtype=np.int64)  # flat step of one minor unit
        offset = 0
        for code in range(8):
            steep, xneg, yneg = code >> 2, (code >> 1) & 1, code & 1
            v = nonfree
            if xneg:
                v = v[:, ::-1]
            if yneg:
                v = v[::-1, :]
            if steep:
                v = v.T
            v = np.ascontiguousarray(v)
            run = _row_run(v)
            t = np.empty((self._nc, *v.shape), dtype=np.uint8)
            for i, q in enumerate(qs):
                t[i] = _cone(v, run, q)
            tables.append(t.ravel())
            self._offsets[code] = offset
            self._row_stride[code] = v.shape[1]
            offset += t.size
        self._table = np.concatenate(tables)
        # numpy's take converts indices to intp anyway
        self._itype = np.int64

    @property
    def nbytes(self) -> int:
        return int(self._table.nbytes)

    def to_cells(self, xy_world: NDArray[np.float64]) -> NDArray[np.float64]:
        """World points -> continuous coordinates in the cropped, padded grid (col, row)."""
        g = self._map.world_to_grid(xy_world)
        g[..., 0] -= self._c0
        g[..., 1] -= self._r0
        return g

    def cast(self, origins_xy: NDArray[np.float64], yaws: NDArray[np.float64],
             bearings: NDArray[np.float64], max_range_m: float,
             limit_m: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Ranges ``(N, B)`` from origins ``(N, 2)`` (world) at angles ``yaws[:, None] + bearings``.

        ``limit_m`` (B,), optional: stop a ray once it is longer than this without a hit and report
        ``max_range_m`` (the beam model only needs ranges up to measured + cutoff).
        """
        origins_xy = np.asarray(origins_xy, dtype=np.float64)
        n = origins_xy.shape[0]
        b = np.asarray(bearings, dtype=np.float64).shape[0]
        out = np.full((n, b), float(max_range_m))
        if n == 0 or b == 0:
            return out
        res = self.resolution_m
        g = self.to_cells(origins_xy)
        x0 = np.floor(g[:, 0])
        y0 = np.floor(g[:, 1])
        inside = (x0 >= 0) & (x0 < self._wp) & (y0 >= 0) & (y0 < self._hp)
        cell0 = np.where(inside, y0 * self._wp + x0, 0).astype(np.int64)
        inside &= ~self._nonfree_flat.take(cell0)
        # nav2: a laser in a non-free (or off-map) cell reads 0
        out[~inside] = 0.0
        pin = np.flatnonzero(inside)
        if pin.size == 0:
            return out
        g = g[pin]
        x0, y0 = x0[pin], y0[pin]
        gyaw = np.asarray(yaws, dtype=np.float64)[pin] - self._map.origin[2]
        ni = pin.size
        reach = max_range_m / res
        rcb = reach * np.cos(bearings)
        rsb = reach * np.sin(bearings)
        klim = None
        if limit_m is not None:
            klim = np.minimum(np.floor(np.asarray(limit_m, dtype=np.float64) / res) + 1.0,
                              2.0**30).astype(np.int32)
        # Blocks of ~128k rays: bounded memory, and the passes' arrays stay in cache.
        block = max(1, _BLOCK_RAYS // b)
        for lo in range(0, ni, block):
            hi = min(ni, lo + block)
            out[pin[lo:hi]] = self._cast_block(g[lo:hi], x0[lo:hi], y0[lo:hi], gyaw[lo:hi],
                                               rcb, rsb, klim, float(max_range_m))
        return out

    def _cast_block(self, g: NDArray[np.float64], x0: NDArray[np.float64],
                    y0: NDArray[np.float64], gyaw: NDArray[np.float64], rcb: NDArray[np.float64],
                    rsb: NDArray[np.float64], klim: NDArray[np.int32] | None, maxr: float
                    ) -> NDArray[np.float64]:
        """Ranges ``(ni, b)`` for particles whose start cells are free."""
        ni, b = g.shape[0], rcb.shape[0]
        res = self.resolution_m
        nb = ni * b
        ws = self._workspace(nb)
        # ray parameters, double-buffered for the compaction: start index (+ cone column), flat
        # step of one minor unit, slope, rounding offset, last major step to check
        cur = [ws[f"{name}0"] for name in _RAY_ARRAYS]
        alt = [ws[f"{name}1"] for name in _RAY_ARRAYS]
        base, sn, slope, c, kmax = (a[:nb].reshape(ni, b) for a in cur[:5])
        # in chunks of ~16k rays: the ~40 elementwise passes of the setup then run in cache
        x0i = x0.astype(np.int64)
        y0i = y0.astype(np.int64)
        # flat start index of each particle in each of the 8 orientations
        starts = np.empty((ni, 8), dtype=np.int64)
        for oc in range(8):
            steep, xneg, yneg = oc >> 2, (oc >> 1) & 1, oc & 1
            u = (self._wp - 1 - x0i) if xneg else x0i
            v = (self._hp - 1 - y0i) if yneg else y0i
            if steep:
                u, v = v, u
            starts[:, oc] = self._offsets[oc] + v * self._row_stride[oc] + u
        step = max(1, _SETUP_CHUNK // b)
        for lo in range(0, ni, step):
            hi = min(ni, lo + step)
            self._setup_rays(g[lo:hi], x0[lo:hi], y0[lo:hi], gyaw[lo:hi], rcb, rsb, klim,
                             starts[lo:hi], base[lo:hi], sn[lo:hi], slope[lo:hi], c[lo:hi],
                             kmax[lo:hi])
        table = self._table
        fbuf, nnbuf, idxbuf = ws["f"], ws["nn"], ws["idx"]
        skipbuf, knbuf, donebuf, d2buf = ws["skip"], ws["kn"], ws["done"], ws["d2"]
        cur[5][:nb] = ws["arange"][:nb]  # ray id
        m = nb
        # first pass: every start cell is free (checked above), k = 0 and n = 0
        # (a ray that jumped past its end parks on km, which the jump proved free)
        np.take(table, cur[0][:m], out=skipbuf[:m])
        np.minimum(skipbuf[:m], cur[4][:m], out=cur[6][:m])
        ranges = ws["ranges"][:nb]
        # Every pass works in preallocated buffers: allocating ~1 MB temporaries per pass makes
        # the allocator map fresh pages each time, which cost as much as the arithmetic.
        while m:
            bs, sn_, sl, cc, km, act, k = (a[:m] for a in cur)
            f, nn, idx = fbuf[:m], nnbuf[:m], idxbuf[:m]
            skip, k_next, done, d2 = skipbuf[:m], knbuf[:m], donebuf[:m], d2buf[:m]
            np.multiply(k, sl, out=f)
            f += cc
            np.copyto(nn, f, casting="unsafe")  # truncation == floor: f > 0
            np.multiply(nn, sn_, out=idx)
            idx += bs
            idx += k
            np.take(table, idx, out=skip)
            # on a non-free cell skip == 0 and k stays at the hit
            np.add(k, skip, out=k_next)
            np.equal(skip, 0, out=done)
            np.greater(k_next, km, out=d2)
            done |= d2
            # A finished ray parks on a cell it has already cleared (its hit, or km which the
            # last jump proved free) and re-reads it harmlessly until the next compaction, where
            # its result is recorded. (np.minimum, not np.where: several times faster.)
            np.minimum(k_next, km, out=k)
            n_done = int(np.count_nonzero(done))
            if n_done > _COMPACT * m or n_done == m:
                sel = np.flatnonzero(done)
                kf = k.take(sel).astype(np.float64)
                nf = nn.take(sel).astype(np.float64)
                r = np.sqrt(kf * kf + nf * nf)
                r *= res
                # no hit within the (possibly truncated) ray: nav2 returns max_range
                r[skip.take(sel) != 0] = maxr
                ranges[act.take(sel)] = r
                if n_done == m:
                    break
                np.logical_not(done, out=d2)
                keep = np.flatnonzero(d2)
                m2 = keep.size
                for src, dst in zip(cur, alt, strict=True):
                    np.take(src[:m], keep, out=dst[:m2])
                cur, alt = alt, cur
                m = m2
        return ranges.reshape(ni, b).copy()

    def _workspace(self, nb: int) -> dict[str, NDArray[Any]]:
        """Buffers for ``nb`` rays, kept between calls (grown when needed)."""
        ws = self._ws
        if ws.get("cap", 0) < nb:
            cap = int(nb * 1.25) + 16
            ws.clear()
            ws["cap"] = cap
            for suffix in ("0", "1"):
                ws["base" + suffix] = np.empty(cap, dtype=np.int64)
                ws["sn" + suffix] = np.empty(cap, dtype=np.int64)
                ws["slope" + suffix] = np.empty(cap)
                ws["c" + suffix] = np.empty(cap)
                ws["kmax" + suffix] = np.empty(cap, dtype=np.int32)
                ws["act" + suffix] = np.empty(cap, dtype=np.int64)
                ws["k" + suffix] = np.empty(cap, dtype=np.int32)
            ws["arange"] = np.arange(cap, dtype=np.int64)
            ws["f"] = np.empty(cap)
            ws["nn"] = np.empty(cap, dtype=np.int64)
            ws["idx"] = np.empty(cap, dtype=np.int64)
            ws["skip"] = np.empty(cap, dtype=np.uint8)
            ws["kn"] = np.empty(cap, dtype=np.int32)
            ws["done"] = np.empty(cap, dtype=bool)
            ws["d2"] = np.empty(cap, dtype=bool)
            ws["ranges"] = np.empty(cap)
        return ws

    def _setup_rays(self, g: NDArray[np.float64], x0: NDArray[np.float64],
                    y0: NDArray[np.float64], gyaw: NDArray[np.float64], rcb: NDArray[np.float64],
                    rsb: NDArray[np.float64], klim: NDArray[np.int32] | None,
                    starts: NDArray[np.int64], base: NDArray[np.int64], sn: NDArray[np.int64],
                    slope_out: NDArray[np.float64], c: NDArray[np.float64],
                    kmax: NDArray[np.int32]) -> None:
        """Per-ray Bresenham parameters for a chunk of particles, written into the out arrays."""
        ni = g.shape[0]
        # end cell offsets (nav2: the cell of origin + max_range * (cos, sin)), from the
        # fractional position in the start cell: floor(g + d) - floor(g) == floor(frac(g) + d)
        cy = np.cos(gyaw)[:, None]
        sy = np.sin(gyaw)[:, None]
        t = cy * rcb
        t -= sy * rsb
        t += (g[:, 0] - x0)[:, None]
        dx = np.floor(t, out=t).astype(np.int32)
        t = sy * rcb
        t += cy * rsb
        t += (g[:, 1] - y0)[:, None]
        dy = np.floor(t, out=t).astype(np.int32)
        del t
        adx = np.abs(dx)
        ady = np.abs(dy)
        dmaj = np.maximum(adx, ady)
        dmin = np.minimum(adx, ady)
        code = (ady > adx).view(np.uint8) << 2
        code |= (dx <= 0).view(np.uint8) << 1
        code |= (dy <= 0).view(np.uint8)
        del adx, ady, dx, dy
        inv_maj = 1.0 / np.maximum(dmaj, 1)
        slope = dmin * inv_maj
        # the narrowest cone: largest q (a power of 2) with slope <= 1 / q, i.e. q <= 2^lg with
        # lg = floor(log2(1 / slope)); frexp gives it exactly (1 / q is a power of 2, so the
        # rounded slope compares like the exact ratio)
        mant, expo = np.frexp(slope)
        lg = (mant == 0.5).view(np.uint8) - expo
        lg += (mant == 0.0).view(np.uint8) * np.int32(64)  # slope 0: any cone
        np.clip(lg, 0, 64, out=lg)
        flat_code = np.add((np.arange(ni, dtype=np.int64) * 8)[:, None], code, dtype=np.int64)
        np.take(starts.ravel(), flat_code, out=base)
        base += self._cone_offset_of_lg.take(lg)
        np.take(self._row_stride, code, out=sn)
        # k limit (inclusive): nav2 checks major steps 0 .. dmaj + 1
        np.add(dmaj, 1, out=kmax)
        if klim is not None:
            np.minimum(kmax, klim[None, :], out=kmax)
        slope_out[...] = slope
        # n(k) = floor((2 k dmin + dmaj) / (2 dmaj)) = floor(k slope + 1/2 + 1/(4 dmaj)), exact
        # in float64 (the +1/(4 dmaj) moves exact ties off the integer without crossing one)
        np.multiply(inv_maj, 0.25, out=c)
        c += 0.5
