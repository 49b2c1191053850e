"""Expected ranges for the beam model: nav2's ``map_calc_range`` (``map/map_range.c``), vectorized.

nav2 walks a Bresenham line cell by cell from the laser's cell towards the cell at ``max_range``
and stops at the first cell that is not free (occupied, unknown or off the map); the range is the
distance between the two cells' indices times the resolution, or ``max_range`` if none is hit.
Note nav2's loop checks one cell *past* the end cell too; we keep that.

This module returns exactly the same cells and ranges, but skips runs of cells it knows are free,
so a ray costs a few numpy passes instead of one per cell:

* The grid is cropped to the free cells' bounding box, padded with a ring of non-free cells, and
  stored in 8 orientations (flips and a transpose) so that every ray goes towards +major / +minor
  in one of them. Each orientation's tables are stored major axis first ([major][minor]): the
  cone sweep below then runs over whole rows where the table lives, with no transposes.
* For every cell of every orientation we precompute the *cone skip* for slopes in ``[0, 1/q]``
  (q in ``raycast_tables.CONE_QS``): the smallest major step ``i >= 1`` at which the cone
  ``{(i, l): 0 <= l <= ceil(i / q)}`` ahead of the cell contains a non-free cell. A Bresenham
  line of slope ``m <= 1/q`` stays inside that cone (its minor offset after ``i`` steps is
  ``floor(i m)`` or ``ceil(i m)``), so it can jump that many steps at once. The cone obeys
  ``cone(c) = box(c) | cone(c + (q, 0)) | cone(c + (q, 1))``, one right-to-left sweep per field
  (:mod:`tagloc_cli.mcl.raycast_tables` builds them).
* A ray of slope ``m`` uses the narrowest cone with ``m <= 1/q``: per numpy pass it reads one
  byte and jumps; most rays finish in 2-4 passes. (Tried: a row-run skip along the ray's row,
  10 % fewer passes, each 50 % dearer; cones matched to slope intervals ``[j/S, (j+1)/S]``, 5-11 %
  fewer passes, no gain in time. The passes left are rays through clutter and rays closing in on
  a wall at a grazing angle, where any cone holding every phase of the line touches it early.)
* Per pass a ray costs 11 elementwise operations on int32 / float64 buffers that are reused
  between calls. A ray is finished when its step ``k`` stops changing (it sits on a non-free cell,
  or it parked one step past its last step to check). Rays are set up and make their first
  passes (where ~75 % of them finish) in chunks of ~32k that stay in cache; the rest go on
  together, dropped from the buffers (compaction) as they finish; the last few (``_WALK_RAYS``)
  are walked cell by cell, ``_WALK_STEPS`` cells per pass. Only each ray's final ``k`` is
  kept: the ranges are computed at the end from ``k`` and the ray's slope, chunk by chunk, and
  :meth:`RangeCaster.cast_reduce` hands each chunk to the beam model while it is in cache
  (filter_speed.py: the beam update at 2 000 particles 0.69x of nav2's -> 0.45x, the same ranges).

DEPARTURE (none in the result): the cell sequence and ranges equal nav2's; only the cell
convention differs, as everywhere in tagloc: a world point is in cell ``floor((x - origin) / res)``
(map_server's rule) while nav2_amcl's ``MAP_GXWX`` rounds, i.e. shifts the grid by half a cell.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import ParamError
from tagloc_cli.maps import OccupancyMap
from tagloc_cli.mcl.raycast_tables import build_cone_tables

# 32k rays (see _chunk_rows): 4-9 % faster than 16k at 2 000 particles (raycast_speed's clouds)
_SETUP_CHUNK = 32768
_BLOCK_RAYS = 131072
_COMPACT = 0.5  # compact the active rays once this fraction has finished
_CHUNK_PASSES = 3  # passes each chunk of rays makes before the rays left go on together
# The last few rays (at most _WALK_RAYS) are walked cell by cell, _WALK_STEPS cells per numpy
# pass: they are rays through clutter (skips of 1-5 cells), and a pass over a handful of rays
# costs its ~25 numpy calls' overhead (on a real map, ~25 such passes per update).
_WALK_RAYS = 64
_WALK_STEPS = 128
_RAY_ARRAYS = ("base", "sn", "slope", "kp", "act", "k")
# n(k) = floor(k slope + _TIE); see _setup_rays
_TIE = 0.5 + 2.0**-30
_MAX_STEPS = 2**20


def hypot_of_integers(x: NDArray[np.float64], y: NDArray[np.float64],
                      out: NDArray[np.float64]) -> NDArray[np.float64]:
    """``sqrt(x*x + y*y)`` into ``out`` for integer-valued float64 ``x``, ``y`` below 2^26 in
    magnitude (the casts' steps: below :data:`_MAX_STEPS`), by OpenCV's ``cv2.magnitude``.

    Bit for bit numpy's ``np.sqrt(x * x + y * y)``: both squares and their sum are integers
    below 2^53, exact however they are formed (OpenCV's SIMD loop may fuse a multiply-add), and
    sqrt is correctly rounded in both. PERF: one pass instead of four (26 against 76 us for
    32k rays here), on the calling thread. Returns ``out``.
    """
    return cv2_into(cv2.magnitude(x, y, out), out) if out.size else out


def cv2_into(got: NDArray[Any], out: NDArray[Any]) -> NDArray[Any]:
    """``out`` holding ``got``, what an OpenCV call given ``dst=out`` returned: OpenCV writes a
    dst it can use and returns it, and returns a new array for one it cannot (a 0-d array, or
    another size; a non-contiguous one raises), copied here. The mcl buffers given to OpenCV
    are never reallocated; the copy keeps the result right should OpenCV ever do so."""
    if got is not out:
        out[...] = got.reshape(out.shape)
    return out


# Per orientation code (4 steep + 2 xneg + yneg): which of a start cell's [x, wp-1-x, y, hp-1-y]
# is its major and its minor coordinate there
_X_COL = np.array([(c >> 1) & 1 for c in range(8)])
_Y_COL = np.array([2 + (c & 1) for c in range(8)])
_MAJOR_COL = np.where(np.arange(8) >= 4, _Y_COL, _X_COL)
_MINOR_COL = np.where(np.arange(8) >= 4, _X_COL, _Y_COL)


def _chunk_rows(ni: int, b: int) -> int:
    """Particles per setup chunk for ``ni`` particles of ``b`` beams: equal chunks of
    ~_SETUP_CHUNK rays, a last one under a quarter full merged into the rest (611 x 60 beams: one
    chunk, not 546 and a tail of 65 paying a chunk's ~100 numpy calls; every ray and particle row
    is computed alike). At most :func:`_chunk_cap`."""
    base = max(1, _SETUP_CHUNK // b)
    k = -(-ni // base)
    if k > 1 and 4 * (ni - (k - 1) * base) < base:
        k -= 1
    return -(-ni // k)


def _chunk_cap(b: int) -> int:
    """The most particles a setup chunk of ``b`` beams takes (a merged tail included): the tiles' rows."""
    base = max(1, _SETUP_CHUNK // b)
    return base + base // 4 + 1


def tile_rows(row: NDArray[Any], reps: int) -> NDArray[Any]:
    """``np.tile(row, reps)`` of a 1-D ``row``: the same values, without np.tile's Python layers
    (7 us a call against 2; several calls an update)."""
    out = np.empty((reps, row.shape[0]), dtype=row.dtype)
    out[...] = row
    return out.reshape(-1)


class RangeCaster:
    """Vectorized ``map_calc_range`` for one map; build once per map (see the benchmark notes).

    The table (:mod:`tagloc_cli.mcl.raycast_tables`) holds 8 bytes per cell and cone (at most
    ``TABLE_BUDGET_BYTES``, fewer cones beyond).
    """

    def __init__(self, occ_map: OccupancyMap) -> None:
        self.resolution_m = float(occ_map.resolution_m)
        self._map = occ_map
        self._ws: dict[str, Any] = {}
        self._tiles: dict[str, NDArray[Any]] = {}  # _run's per-beam tiles of the last bearings
        self._tiles_key: tuple[bytes, float] | None = None
        t = build_cone_tables(occ_map)
        self._r0, self._c0, self._hp, self._wp = t.r0, t.c0, t.hp, t.wp
        self._nonfree_flat = t.nonfree_flat
        self.cone_qs = t.cone_qs
        self._cone_offset_of_u = t.cone_offset_of_u
        self._table, self._offsets, self._major_stride = t.table, t.offsets, t.major_stride

    @property
    def nbytes(self) -> int:
        return int(self._table.nbytes)

    def to_cells(self, xy_world: NDArray[np.float64]) -> NDArray[np.float64]:
        """World points -> continuous coordinates in the cropped, padded grid (col, row)."""
        m = self._map
        # (a zero's sign, the only difference for finite points, is kept by no cell or fraction)
        g = m.unrotated_to_grid(xy_world) if m.unrotated else m.world_to_grid(xy_world)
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
        return self._run(origins_xy, yaws, bearings, max_range_m, limit_m, None)

    def cast_reduce(self, origins_xy: NDArray[np.float64], yaws: NDArray[np.float64],
                    bearings: NDArray[np.float64], max_range_m: float,
                    reduce: Callable[[NDArray[np.float64]], NDArray[np.float64]],
                    limit_m: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """``reduce(ranges)`` per particle, ``(N,)``: the same as ``reduce(self.cast(...))``.

        ``reduce`` maps ranges ``(rows, B)`` to ``(rows,)`` and is called on chunks of particles as
        their ranges are ready (while they are in cache), so no ``(N, B)`` array is built.
        """
        return self._run(origins_xy, yaws, bearings, max_range_m, limit_m, reduce)

    def _run(self, origins_xy: NDArray[np.float64], yaws: NDArray[np.float64],
             bearings: NDArray[np.float64], max_range_m: float,
             limit_m: NDArray[np.float64] | None,
             reduce: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None
             ) -> NDArray[np.float64]:
        origins_xy = np.asarray(origins_xy, dtype=np.float64)
        bearings = np.asarray(bearings, dtype=np.float64)
        n, b = origins_xy.shape[0], bearings.shape[0]
        if reduce is not None and b == 0:
            return reduce(np.zeros((n, 0)))
        out = np.full((n, b), float(max_range_m)) if reduce is None else np.empty(n)
        if n == 0 or b == 0:
            return out
        res = self.resolution_m
        g = self.to_cells(origins_xy)
        x0, y0 = np.floor(g[:, 0]), np.floor(g[:, 1])
        inside = (x0 >= 0) & (x0 < self._wp) & (y0 >= 0) & (y0 < self._hp)
        cell0 = np.where(inside, y0 * self._wp + x0, 0).astype(np.int64)
        inside &= ~self._nonfree_flat.take(cell0)
        # a NaN or infinite yaw has no direction: read 0 as a non-finite origin does (such a ray
        # would never finish the walk). Here, not in each model, so every caller is covered.
        yaws = np.asarray(yaws, dtype=np.float64)
        inside &= np.isfinite(yaws)
        # nav2: a laser in a non-free (or off-map) cell reads 0
        if reduce is None:
            out[~inside] = 0.0
        elif not inside.all():
            out[~inside] = reduce(np.zeros((1, b)))[0]
        pin = inside.nonzero()[0]
        if pin.size == 0:
            return out
        if pin.size < n:  # (every particle on a free cell, the usual case: no copies)
            g, x0, y0, yaws = g[pin], x0[pin], y0[pin], yaws[pin]
        gyaw = yaws - self._map.origin[2]
        ni = pin.size
        reach = max_range_m / res
        if not reach + 2.0 < _MAX_STEPS:
            raise ParamError(f"the beam model casts rays of {max_range_m} m on a {res} m grid, "
                             f"{reach:.0f} cells; expected at most {_MAX_STEPS - 2} (lower "
                             "laser_max_range)")
        # Per-beam terms tiled over one chunk of particles (row-major (particle, beam) order):
        # elementwise products of equal-shape arrays are faster than broadcasts.
        # PERF: those of the bearings alone are kept for the next call (a replay's scans use the
        # same beams; the key is the bearings' bytes, so any change rebuilds them).
        cap = _chunk_cap(b)  # follows from the bearings' count, in the key
        key = (bearings.tobytes(), reach)
        if self._tiles_key != key:
            self._tiles = {"rcb": tile_rows(reach * np.cos(bearings), cap),
                           "rsb": tile_rows(reach * np.sin(bearings), cap),
                           "p8": np.repeat(np.arange(cap, dtype=np.intp) * 8, b)}
            for a in self._tiles.values():
                a.setflags(write=False)  # kept: read only
            self._tiles_key = key
        tiles = dict(self._tiles)
        if limit_m is not None:
            # a ray may stop once past its limit (in major steps: a step is >= one cell long)
            klim = np.minimum(np.floor(np.asarray(limit_m, dtype=np.float64) / res) + 2.0,
                              2.0**30).astype(np.int32)
            tiles["kp"] = tile_rows(klim, min(cap, ni))  # (the rows a chunk can take)
        # Blocks of ~128k rays: bounded memory, and the passes' arrays stay in cache.
        block = max(1, _BLOCK_RAYS // b)
        for lo in range(0, ni, block):
            hi = min(ni, lo + block)
            rows = pin[lo:hi] if ni < n else slice(lo, hi)
            out[rows] = self._cast_block(g[lo:hi], x0[lo:hi], y0[lo:hi], gyaw[lo:hi], b, tiles,
                                         float(max_range_m), reduce)
        return out

    def _cast_block(self, g: NDArray[np.float64], x0: NDArray[np.float64],
                    y0: NDArray[np.float64], gyaw: NDArray[np.float64], b: int,
                    tiles: dict[str, NDArray[Any]], maxr: float,
                    reduce: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None
                    ) -> NDArray[np.float64]:
        """Ranges ``(ni, b)`` (or their ``reduce``, ``(ni,)``) for particles whose start cells are
        free."""
        ni = g.shape[0]
        nb = ni * b
        per_chunk, cap = _chunk_rows(ni, b), _chunk_cap(b)
        ws = self._workspace(nb, cap * b)
        # In ray order: slope, kp (one past the last major step to check), final step k.
        slope_full = ws["slope_full"][:nb]
        kp_full = ws["kp_full"][:nb]
        kfin = ws["kfin"][:nb]
        # Rays still running after the first passes, double-buffered for the compaction: start
        # index (+ cone plane), flat step of one major unit, slope, kp, ray id, current step k.
        cur = [ws[f"{name}0"] for name in _RAY_ARRAYS]
        alt = [ws[f"{name}1"] for name in _RAY_ARRAYS]
        # flat start index of each particle in each of the 8 orientations: its (major, minor)
        # cell there is a column of [x, flipped x, y, flipped y] (PERF: one pass over (ni, 8)
        # arrays, not 8 over (ni,) ones)
        x0i, y0i = x0.astype(np.int64), y0.astype(np.int64)
        cols = np.stack([x0i, self._wp - 1 - x0i, y0i, self._hp - 1 - y0i], axis=1)
        starts = np.empty((ni, 8), dtype=np.int32)
        u = cols[:, _MAJOR_COL]
        u *= self._major_stride
        u += self._offsets
        u += cols[:, _MINOR_COL]
        starts[...] = u
        # Chunks of ~32k rays: the setup and the first passes (where most rays finish) work on
        # arrays that stay in cache; the rays left then go on together.
        m = 0
        for lo in range(0, ni, per_chunk):
            hi = min(ni, lo + per_chunk)
            r0, r1 = lo * b, hi * b
            mc = r1 - r0
            bs, sn = ws["c_base"][:mc], ws["c_sn"][:mc]
            sl, kp = slope_full[r0:r1], kp_full[r0:r1]
            self._setup_rays(ws, tiles, b, g[lo:hi], x0[lo:hi], y0[lo:hi], gyaw[lo:hi],
                             starts[lo:hi], bs, sn, sl, kp)
            k, k_next, done = ws["c_k0"][:mc], ws["c_k1"][:mc], ws["done"][:mc]
            # first pass: every start cell is free (checked above), k = 0 and n = 0
            ibuf, skip = ws["idx64"][:mc], ws["skip"][:mc]
            np.copyto(ibuf, bs)
            self._table.take(ibuf, out=skip, mode="wrap")
            np.minimum(skip, kp, out=k)
            for i in range(_CHUNK_PASSES):
                # only the last pass's "done" is used
                self._pass(ws, bs, sn, sl, kp, k, k_next, done if i == _CHUNK_PASSES - 1 else None)
                k, k_next = k_next, k
            kfin[r0:r1] = k
            keep = np.logical_not(done, out=done).nonzero()[0]
            m2 = m + keep.size
            for i, src in ((0, bs), (1, sn), (2, sl), (3, kp), (5, k)):
                src.take(keep, out=cur[i][m:m2], mode="wrap")
            np.add(keep, r0, out=cur[4][m:m2])  # ray id (intp, as keep)
            m = m2
        knbuf = ws["kn"]
        while m:
            bs, sn, sl, kp, act, k = (a[:m] for a in cur)
            if m <= _WALK_RAYS:
                self._walk(bs, sn, sl, kp, act, k, kfin)
                break
            k_next, done = knbuf[:m], ws["done"][:m]
            self._pass(ws, bs, sn, sl, kp, k, k_next, done)
            # the new k is k_next: swap the buffers instead of copying
            knbuf, cur[5] = cur[5], knbuf
            n_done = int(np.count_nonzero(done))
            if n_done > _COMPACT * m or n_done == m:
                # record every ray's k; the unfinished ones are overwritten later
                kfin[act] = k_next
                if n_done == m:
                    break
                keep = np.logical_not(done, out=done).nonzero()[0]
                m2 = keep.size
                for src, dst in zip(cur, alt, strict=True):
                    src[:m].take(keep, out=dst[:m2], mode="wrap")
                cur, alt = alt, cur
                m = m2
        # ranges from the final steps: n = n(k) as in the passes, range = |(k, n)| cells; a ray
        # parked on kp met nothing up to its last step (nav2: max_range). In chunks (cache).
        out = np.empty((ni, b) if reduce is None else ni)
        rbuf = ws["s_dx"]
        for lo in range(0, ni, per_chunk):
            hi = min(ni, lo + per_chunk)
            r0, r1 = lo * b, hi * b
            kf = ws["s_dy"][:r1 - r0]
            np.copyto(kf, kfin[r0:r1])
            n = np.multiply(kf, slope_full[r0:r1], out=ws["s_t"][:r1 - r0])
            n += _TIE
            np.floor(n, out=n)
            r = hypot_of_integers(kf, n, out.reshape(-1)[r0:r1] if reduce is None
                                  else rbuf[:r1 - r0])
            r *= self.resolution_m
            r[kfin[r0:r1] >= kp_full[r0:r1]] = maxr
            if reduce is not None:
                out[lo:hi] = reduce(r.reshape(hi - lo, b))
        return out

    def _pass(self, ws: dict[str, Any], bs: NDArray[np.int32], sn: NDArray[np.int32],
              sl: NDArray[np.float64], kp: NDArray[np.int32], k: NDArray[np.int32],
              k_next: NDArray[np.int32], done: NDArray[np.bool_] | None) -> None:
        """One jump of every ray: ``k_next`` from ``k``; ``done`` (if given) where k stopped
        changing."""
        m = k.shape[0]
        f, nn, idx = ws["f"][:m], ws["nn"][:m], ws["idx"][:m]
        ibuf, skip = ws["idx64"][:m], ws["skip"][:m]
        np.multiply(k, sl, out=f)
        f += _TIE
        np.copyto(nn, f, casting="unsafe")  # truncation == floor: f > 0
        np.multiply(k, sn, out=idx)
        idx += bs
        idx += nn
        # take() wants intp indices: converting once here beats int64 arithmetic
        np.copyto(ibuf, idx)
        # mode="wrap": the indices are always in range (no wrap happens), and numpy's take skips
        # its bounds checks in that mode (40 % faster). The ndarray method throughout, not
        # np.take: the function's Python wrapper costs ~1 us a call, ~50 calls an update.
        self._table.take(ibuf, out=skip, mode="wrap")
        # On a non-free cell skip == 0: k stays at the hit. A ray whose jump passes its last
        # step km = kp - 1 parks on kp: the jump proved km free, so kp is at most the landing
        # cell, inside the padded grid. Either way k stops changing: done.
        np.add(k, skip, out=k_next)
        np.minimum(k_next, kp, out=k_next)
        if done is not None:
            np.equal(k_next, k, out=done)

    def _walk(self, bs: NDArray[np.int32], sn: NDArray[np.int32], sl: NDArray[np.float64],
              kp: NDArray[np.int32], act: NDArray[np.intp], k: NDArray[np.int32],
              kfin: NDArray[np.int32]) -> None:
        """Finish the rays ``act`` cell by cell: ``kfin[act]`` = the first step from ``k`` on whose
        cell is not free, or ``kp`` (parked) if none is before it: the step the passes reach.

        Each numpy pass checks the steps ``k .. k + _WALK_STEPS - 1`` of every ray (``k``, a
        landing, is not checked yet), with n(k) computed as in :meth:`_pass`. Steps past a ray's
        first non-free cell may leave the grid: their indices are garbage (int32 may wrap) but
        never used, and ``take``'s ``mode="wrap"`` keeps every lookup in bounds.
        """
        steps = np.arange(_WALK_STEPS, dtype=np.int32)
        while act.size:
            kk = np.add(k[:, None], steps)
            np.minimum(kk, kp[:, None], out=kk)
            f = np.multiply(kk, sl[:, None])
            f += _TIE
            nn = f.astype(np.int32)
            idx = np.multiply(kk, sn[:, None])
            idx += bs[:, None]
            idx += nn
            stop = self._table.take(idx, mode="wrap") == 0
            stop |= kk >= kp[:, None]
            first = stop.argmax(axis=1)
            rows = np.arange(act.size)
            hit = stop[rows, first]
            kfin[act[hit]] = kk[rows[hit], first[hit]]
            go = ~hit
            bs, sn, sl, kp, act = bs[go], sn[go], sl[go], kp[go], act[go]
            k = kk[go, -1] + 1

    def _workspace(self, nb: int, chunk: int) -> dict[str, NDArray[Any]]:
        """Buffers for ``nb`` rays in chunks of ``chunk``, kept between calls (grown as needed)."""
        ws = self._ws
        if ws.get("cap", 0) < nb or ws.get("chunk", 0) < chunk:
            cap = max(int(nb * 1.25) + 16, chunk)
            ws.clear()
            ws["cap"], ws["chunk"] = cap, chunk
            for suffix in ("0", "1"):
                ws["base" + suffix] = np.empty(cap, dtype=np.int32)
                ws["sn" + suffix] = np.empty(cap, dtype=np.int32)
                ws["slope" + suffix] = np.empty(cap)
                ws["kp" + suffix] = np.empty(cap, dtype=np.int32)
                # intp: kfin[act] = ... with intp indices is 3x faster than put() (which
                # converts the indices and checks them) and 2x faster than with int32 ones
                ws["act" + suffix] = np.empty(cap, dtype=np.intp)
                ws["k" + suffix] = np.empty(cap, dtype=np.int32)
            # per ray (cap), then scratch for one chunk of rays
            for size, names, dt in (
                    (cap, ("slope_full", "f"), np.float64),
                    (cap, ("kp_full", "kfin", "nn", "idx", "kn"), np.int32),
                    (cap, ("idx64",), np.intp), (cap, ("skip",), np.uint8), (cap, ("done",), bool),
                    (chunk, ("c_base", "c_sn", "c_k0", "c_k1", "s_i32"), np.int32),
                    (chunk, ("s_dx", "s_dy", "s_t", "s_c", "s_s"), np.float64),
                    (chunk, ("s_code",), np.uint8), (chunk, ("s_flag",), bool),
                    (chunk, ("s_i1", "s_i2"), np.intp)):
                for name in names:
                    ws[name] = np.empty(size, dtype=dt)
        return ws

    def _setup_rays(self, ws: dict[str, NDArray[Any]], tiles: dict[str, NDArray[Any]], b: int,
                    g: NDArray[np.float64], x0: NDArray[np.float64], y0: NDArray[np.float64],
                    gyaw: NDArray[np.float64], starts: NDArray[np.int32], base: NDArray[np.int32],
                    sn: NDArray[np.int32], slope: NDArray[np.float64], kp: NDArray[np.int32]
                    ) -> None:
        """Per-ray Bresenham parameters for a chunk of particles, into the flat out arrays."""
        ni = g.shape[0]
        mc = ni * b
        dx, dy, t, c, s = (ws[name][:mc] for name in ("s_dx", "s_dy", "s_t", "s_c", "s_s"))
        code, flag = ws["s_code"][:mc], ws["s_flag"][:mc]
        i1, i2, i32 = ws["s_i1"][:mc], ws["s_i2"][:mc], ws["s_i32"][:mc]
        rcb, rsb = tiles["rcb"][:mc], tiles["rsb"][:mc]
        np.copyto(c.reshape(ni, b), np.cos(gyaw)[:, None])
        np.copyto(s.reshape(ni, b), np.sin(gyaw)[:, None])
        # end cell offsets (nav2: the cell of origin + max_range * (cos, sin)), from the
        # fractional position in the start cell: floor(g + d) - floor(g) == floor(frac(g) + d)
        np.multiply(c, rcb, out=dx)
        np.multiply(s, rsb, out=t)
        dx -= t
        np.copyto(t.reshape(ni, b), (g[:, 0] - x0)[:, None])
        dx += t
        np.floor(dx, out=dx)
        np.multiply(s, rcb, out=dy)
        np.multiply(c, rsb, out=t)
        dy += t
        np.copyto(t.reshape(ni, b), (g[:, 1] - y0)[:, None])
        dy += t
        np.floor(dy, out=dy)
        # orientation code: 4 * steep + 2 * (dx <= 0) + (dy <= 0)
        u8 = flag.view(np.uint8)
        np.less_equal(dx, 0.0, out=flag)
        np.add(u8, u8, out=code)  # 2 * flag: uint8 adds are faster than left_shift
        np.less_equal(dy, 0.0, out=flag)
        code |= u8
        adx, ady = np.abs(dx, out=dx), np.abs(dy, out=dy)
        np.greater(ady, adx, out=flag)
        # flat step of one major unit: the minor extent of the orientation's table
        np.multiply(u8, self._major_stride[4] - self._major_stride[0], out=sn)
        sn += self._major_stride[0]
        u8 += u8
        u8 += u8
        code |= u8
        dmaj, dmin = np.maximum(adx, ady, out=t), np.minimum(adx, ady, out=adx)  # in this order
        # nav2 checks major steps 0 .. dmaj + 1; kp is one past the last step to check
        np.add(dmaj, 2.0, out=kp, casting="unsafe")
        if "kp" in tiles:
            np.minimum(kp, tiles["kp"][:mc], out=kp)
        np.maximum(dmaj, 1.0, out=dmaj)
        np.divide(dmin, dmaj, out=slope)
        # the narrowest cone: the largest q (a power of 2) with slope <= 1 / q. 1 / q is a
        # multiple of 1 / 256, so ceil(256 slope) decides it exactly (the rounded slope
        # compares like the exact ratio dmin / dmaj against a power of 2)
        u = np.multiply(slope, 256.0, out=ady)
        np.ceil(u, out=u)
        np.copyto(i2, u, casting="unsafe")
        np.add(tiles["p8"][:mc], code, out=i1)
        starts.ravel().take(i1, out=base, mode="wrap")  # in range: see _pass
        self._cone_offset_of_u.take(i2, out=i32, mode="wrap")
        base += i32
        # n(k) = floor((2 k dmin + dmaj) / (2 dmaj)) = floor(k dmin / dmaj + 1/2): exact with
        # floor(k slope + _TIE) as long as dmaj < 2^20. Exact ties (an integer) must stay, any
        # other value is at least 1 / (2 dmaj) > 2^-21 below the next integer; the rounding
        # error of k slope + 1/2 is below 2^-32, so the 2^-30 nudge keeps ties and crosses none.
