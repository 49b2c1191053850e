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
  (q in ``CONE_QS``): the smallest major step ``i >= 1`` at which the cone
  ``{(i, l): 0 <= l <= ceil(i / q)}`` ahead of the cell contains a non-free cell. A Bresenham
  line of slope ``m <= 1/q`` stays inside that cone (its minor offset after ``i`` steps is
  ``floor(i m)`` or ``ceil(i m)``), so it can jump that many steps at once. The cone obeys
  ``cone(c) = box(c) | cone(c + (q, 0)) | cone(c + (q, 1))``, one right-to-left sweep per field.
* A ray of slope ``m`` uses the narrowest cone with ``m <= 1/q``: per numpy pass it reads one
  byte and jumps; most rays finish in 2-4 passes. (A row-run skip that follows the ray within its
  current row was tried: 10 % fewer passes, each 50 % dearer. Cones matched to the ray's slope
  interval, ``[j/S, (j+1)/S]`` with sub-cones at ``(S, j)`` and ``(S, j+1)``, were tried too:
  exact, 11 % fewer passes on the aces map and 5 % on the corridor benchmark, no gain in time.
  The passes left are rays through clutter and rays closing in on a wall at a grazing angle,
  where any cone that holds every phase of the line touches the wall a cell early.)
* Per pass a ray costs 11 elementwise operations on int32 / float64 buffers that are reused
  between calls. A ray is finished when its step ``k`` stops changing (it sits on a non-free cell,
  or it parked one step past its last step to check). Rays are set up and make their first
  passes (where ~75 % of them finish) in chunks of ~32k that stay in cache; the rest go on
  together, dropped from the buffers (compaction) as they finish; the last few (``_WALK_RAYS``)
  are walked cell by cell, ``_WALK_STEPS`` cells per pass. Only each ray's final ``k`` is
  kept: the ranges are computed at the end from ``k`` and the ray's slope, chunk by chunk, and
  :meth:`RangeCaster.cast_reduce` hands each chunk to the beam model while it is in cache.
  (``benchmarks/filter_speed.py``: the beam update at 2 000 particles took 0.69x of nav2's
  before this layout of the passes, 0.45x after, with bit-identical ranges.)

DEPARTURE (none in the result): the cell sequence and ranges equal nav2's; only the cell
convention differs, as everywhere in tagloc: a world point is in cell ``floor((x - origin) / res)``
(map_server's rule) while nav2_amcl's ``MAP_GXWX`` rounds, i.e. shifts the grid by half a cell.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import MapError, ParamError
from tagloc_cli.maps import OccupancyMap

# Seven cones: dropping q = 32 and 128 left every ray's passes unchanged on the recorded
# updates of aces, jarvis and the corridor benchmark (3.702 -> 3.704 ray-passes per ray on aces,
# equal on the other two) and saves 2/9 of the table's bytes and of its cone sweeps.
CONE_QS = (1, 2, 4, 8, 16, 64, 256)
# Fewer cones when the table would be too large (8 orientations x cells x one byte per cone).
# (1, 2, 4, 16, 256): +2 % ray-passes on aces; (1, 4, 16, 64, 256) was +18 %
COARSE_QS = ((1, 2, 4, 16, 256), (1, 4, 16), (1,))
TABLE_BUDGET_BYTES = 128 * 2**20
# 32k rays: one chunk for ~500 particles x 60 beams (half the setup's calls), and 4-9 % faster
# than 16k at 2 000 particles too (raycast_speed's clouds on the aces and corridor maps)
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
_CAP = 255  # skips are stored as uint8; a capped skip is still a valid (shorter) skip
# Per orientation code (4 steep + 2 xneg + yneg): which of a start cell's [x, wp-1-x, y, hp-1-y]
# is its major and its minor coordinate there
_X_COL = np.array([(c >> 1) & 1 for c in range(8)])
_Y_COL = np.array([2 + (c & 1) for c in range(8)])
_MAJOR_COL = np.where(np.arange(8) >= 4, _Y_COL, _X_COL)
_MINOR_COL = np.where(np.arange(8) >= 4, _X_COL, _Y_COL)


def _row_run(nonfree: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Per cell: smallest i >= 1 with ``nonfree[y, x + i]`` (capped); the tests' reference for
    :func:`_run_major`."""
    w = nonfree.shape[1]
    big = w + _CAP + 1
    cols = np.arange(w)
    idx = np.where(nonfree, cols[None, :], big)
    suffix_min = np.minimum.accumulate(idx[:, ::-1], axis=1)[:, ::-1]
    nxt = np.full_like(suffix_min, big)
    nxt[:, :-1] = suffix_min[:, 1:]
    return np.minimum(nxt - cols[None, :], _CAP)


def _cone_reference(nonfree: NDArray[np.bool_], run: NDArray[np.int64], q: int) -> NDArray[np.int64]:
    """Cone skip for slopes in [0, 1/q] towards +x (major) and +y (minor); 0 on non-free cells.

    As first written (int64, column blocks, [minor][major] layout): the reference that the tests
    compare :func:`_cone_major` with."""
    h, w = nonfree.shape
    far = _CAP + q
    s = np.full((h + 1, w + q), far, dtype=np.int64)
    r = np.minimum(run, q + 1)
    r_next_row = np.vstack([r[1:], np.full((1, w), q + 1)])
    box = np.minimum(r, r_next_row)
    box = np.where(box <= q, box, far)
    for x_end in range(w, 0, -q):
        x0 = max(0, x_end - q)
        a = s[:h, x0 + q:x_end + q]
        b = s[1:h + 1, x0 + q:x_end + q]
        s[:h, x0:x_end] = np.minimum(box[:, x0:x_end], np.minimum(a, b) + q)
    out = np.minimum(s[:h, :w], _CAP)
    out[nonfree] = 0
    return out


def _run_major(nonfree_t: NDArray[np.bool_]) -> NDArray[np.int16]:
    """:func:`_row_run` of ``nonfree_t.T``, transposed (major axis first): per cell, the smallest
    ``i >= 1`` with ``nonfree_t[x + i, y]`` (capped). The suffix minimum runs down axis 0, over
    whole contiguous rows; int16 where the indices fit (half the bytes of int32: 1.9 -> 1.35 ms
    for one of the corridor map's orientations)."""
    w = nonfree_t.shape[0]
    big = w + _CAP + 1
    dt = np.int16 if big < 2**15 else np.int32
    xs = np.arange(w, dtype=dt)[:, None]
    idx = np.full(nonfree_t.shape, big, dtype=dt)
    np.copyto(idx, xs, where=nonfree_t)
    # nxt[x] = min over x' >= x of idx: the first non-free cell at or after x
    nxt = np.minimum.accumulate(idx[::-1], axis=0)[::-1]
    out = np.empty(nonfree_t.shape, dtype=np.int16)
    out[-1] = _CAP
    # the first non-free cell strictly after x is nxt[x + 1] (the rows past the grid are free)
    np.subtract(nxt[1:], xs[:-1], out=idx[:-1])
    np.minimum(idx[:-1], _CAP, out=out[:-1], casting="unsafe")
    return out


def _box_major(nonfree_t: NDArray[np.bool_], run_t: NDArray[np.int16] | None = None,
               out: NDArray[np.int16] | None = None) -> NDArray[np.int16]:
    """Per cell (major axis first): the smallest ``i >= 1`` with a non-free cell at ``(x + i, y)``
    or ``(x + i, y + 1)`` (capped; the row past the grid counts as free), 0 on non-free cells.
    The box of every cone ``q`` is this where it is ``<= q`` (computed once for all cones).
    ``run_t``: :func:`_run_major` of ``nonfree_t`` if already known; ``out``: where to write it
    (a view of the caster's stacked boxes), else a new array."""
    if run_t is None:
        run_t = _run_major(nonfree_t)
    box = np.empty_like(run_t) if out is None else out
    np.minimum(run_t[:, :-1], run_t[:, 1:], out=box[:, :-1])
    box[:, -1] = run_t[:, -1]
    box[nonfree_t] = 0
    return box


def _sweep_elements(box_shape: tuple[int, ...], q: int) -> int:
    """The int16 elements :func:`_cone_major` takes of its scratch for a ``box`` of that shape."""
    w, h = box_shape[0], box_shape[-1]
    k = math.prod(box_shape[1:-1])
    return (w + q) * k * (h + 1) + q * k * h


def _cone_major(box: NDArray[np.int16], q: int, out: NDArray[np.uint8],
                scratch: NDArray[np.int16] | None = None) -> None:
    """Cone skip for slopes in [0, 1/q] (module docstring) in the tables' layout, major axis first:
    ``out[x, y] = _cone_reference(nonfree, run, q)[y, x]`` (``box`` from :func:`_box_major`),
    written as uint8. ``box`` and ``out`` may also be ``(major, k, minor)``: k tables of one shape
    swept together (``out`` may be a strided view).

    The recursion ``cone(c) = box(c) | cone(c + (q, 0)) | cone(c + (q, 1))`` swept from the far
    end in blocks of q major steps, which only depend on the steps >= q further: each block is q
    contiguous rows, so the sweep reads and writes whole cache lines; int16 values. Non-free cells
    get a box of 0 from the start (their cone is 0); that changes no other cell's cone (a non-free
    cell a sub-cone starts at lies in the box of the cell it bounds, which is then <= q already).
    Built where the table stores it: no transposes (building took 1.9x as long with them).

    The whole capped box serves as the cone's first term, not only its part ``<= q`` (which the
    reference takes): a box hit beyond ``q`` steps (minor offset 0 or 1) lies inside the cone too,
    so the sweep's cone is never above it, and a capped box (``_CAP``, no hit) is never below the
    capped cone. Every value then stays ``<= _CAP``, and the grid's far end is ``_CAP`` ("nothing
    within reach"). PERF: no np.where per cone and no clamping pass at the end (the corridor map's
    sweeps 64 -> 29 ms).
    PERF: for small q the sweep is a few thousand numpy calls on short rows, whose per-call cost
    outweighs their data: the four orientations of one major length share each call (the
    corridor map's tables: 0.075 -> 0.045 s).
    ``scratch``: a 1-D int16 array of at least :func:`_sweep_elements` elements, reused by the
    caller across cones. PERF: a fresh sweep buffer per cone is a fresh mapping of a few MB, each
    of its pages faulted in on first write (the corridor map's cold build: ~40 -> ~25 ms sweeping).
    """
    if q > _CAP:
        # every sub-cone starts more than _CAP steps ahead: the capped cone is the box (<= _CAP)
        np.copyto(out, box, casting="unsafe")
        return
    w, h = box.shape[0], box.shape[-1]
    mid = box.shape[1:-1]
    flat = _flat_rows(box)
    if flat is not None:
        box, mid, h = flat, (), flat.shape[1]
    n_s = (w + q) * math.prod(mid) * (h + 1)
    n_tmp = q * math.prod(mid) * h
    if scratch is None or scratch.shape[0] < n_s + n_tmp:
        scratch = np.empty(n_s + n_tmp, dtype=np.int16)
    s_t = scratch[:n_s].reshape(w + q, *mid, h + 1)  # rows < w are written before read
    s_t[w:] = _CAP
    s_t[..., h] = _CAP
    tmp = scratch[n_s:n_s + n_tmp].reshape(q, *mid, h)
    step = np.int16(q)
    # PERF: the sub-cones' two views made once, a block is then three slices along the major
    # axis (small q: a few thousand blocks; the corridor map's sweeps 16.4 -> 14.6 ms)
    lo, hi = s_t[..., :h], s_t[..., 1:h + 1]
    minimum = np.minimum
    # columns x .. x+q-1 only depend on columns >= x+q: sweep in blocks of q columns
    x_end = w
    while x_end > 0:
        x0 = x_end - q
        t = tmp
        if x0 < 0:  # the last block, at the grid's near end
            x0 = 0
            t = tmp[:x_end]
        minimum(lo[x0 + q:x_end + q], hi[x0 + q:x_end + q], out=t)
        t += step
        minimum(box[x0:x_end], t, out=lo[x0:x_end])
        x_end = x0
    np.copyto(out, lo[:w].reshape(out.shape), casting="unsafe")


def _flat_rows(box: NDArray[np.int16]) -> NDArray[np.int16] | None:
    """``box`` (major, [k,] minor) as (major, k * minor) flat rows when every table's last minor
    column is non-free (box 0: the caster's padded grids), else None.

    Cell j's sub-cones read j and j + 1 of the row ahead; at a table's last minor column that
    pair straddles two tables, but the cell's box is 0, so its cone is 0 whatever it reads (as
    with the sweep's own padding column). :func:`_cone_major` then sweeps k tables as one, each
    block one contiguous 2-D slice. PERF: 2-2.5x faster per sweep than the (major, k, minor + 1)
    form (the corridor map's four steep orientations, q = 1: 6.8 -> 3.1 ms); the corridor map's
    whole construction 0.052 -> 0.046 s CPU.
    """
    h = box.shape[-1]
    if box.flags.c_contiguous and h > 1 and not box[..., h - 1].any():
        return box.reshape(box.shape[0], -1)
    return None


def tile_rows(row: NDArray[Any], reps: int) -> NDArray[Any]:
    """``np.tile(row, reps)`` of a 1-D ``row``: the same values, without np.tile's Python layers
    (7 us a call against 2; several calls an update)."""
    out = np.empty((reps, row.shape[0]), dtype=row.dtype)
    out[...] = row
    return out.reshape(-1)


class RangeCaster:
    """Vectorized ``map_calc_range`` for one map; build once per map (see the benchmark notes).

    The table holds 8 bytes per cell and cone (at most TABLE_BUDGET_BYTES, fewer cones beyond).
    """

    def __init__(self, occ_map: OccupancyMap) -> None:
        self.resolution_m = float(occ_map.resolution_m)
        self._map = occ_map
        self._ws: dict[str, Any] = {}
        self._tiles: dict[str, NDArray[Any]] = {}  # _run's per-beam tiles of the last bearings
        self._tiles_key: tuple[bytes, float] | None = None
        free = occ_map.free  # nav2: occ_state == -1 <=> value 0; anything else stops a ray
        # the free cells' bounding box from the rows and columns holding one (PERF: np.nonzero's
        # index arrays, MBs on a large map, were only needed for their extremes)
        in_rows, in_cols = np.flatnonzero(free.any(axis=1)), np.flatnonzero(free.any(axis=0))
        if in_rows.size == 0:
            # no free cell: every ray stops at once
            self._r0, self._c0, hp, wp = 0, 0, 3, 3
            nonfree = np.ones((3, 3), dtype=bool)
        else:
            self._r0, self._c0 = int(in_rows[0]) - 1, int(in_cols[0]) - 1
            hp = int(in_rows[-1]) - self._r0 + 2
            wp = int(in_cols[-1]) - self._c0 + 2
            nonfree = np.ones((hp, wp), dtype=bool)  # with a ring of non-free cells
            np.logical_not(free[self._r0 + 1:self._r0 + hp - 1, self._c0 + 1:self._c0 + wp - 1],
                           out=nonfree[1:-1, 1:-1])
        self._hp, self._wp = hp, wp
        self._nonfree_flat = nonfree.ravel()
        qs: tuple[int, ...] = CONE_QS
        for cand in (CONE_QS, *COARSE_QS):
            qs = cand
            if 8 * hp * wp * len(cand) <= TABLE_BUDGET_BYTES:
                break
        self.cone_qs = qs
        if 8 * hp * wp * len(qs) >= 2**31:
            # the rays' flat indices into the table are int32
            raise MapError(f"map of {occ_map.rows} x {occ_map.cols} cells is too large for the beam "
                           "model's ray caster (its table would exceed 2^31 bytes)")
        # ceil(256 slope) (0..256) -> the narrowest usable cone: the largest q with q <= 1 / slope
        # (u = 0: the widest, len(qs) - 1; q = 1 always qualifies: u <= 256)
        fits = np.array(qs, dtype=np.int64)[None, :] * np.arange(257, dtype=np.int64)[:, None] <= 256
        cone_of_u = len(qs) - 1 - np.argmax(fits[:, ::-1], axis=1)
        # layout: [orientation][cone][major][minor], one byte per cell; a ray's cone is a fixed
        # offset (cone index * plane). Major-first, the tables are built where they are stored,
        # without transposes (the cone sweep runs along the major axis over whole rows).
        self._plane = hp * wp
        self._cone_offset_of_u = (cone_of_u * self._plane).astype(np.int32)
        self._nc = len(qs)
        self._table = np.empty(8 * self._nc * self._plane, dtype=np.uint8)
        self._offsets = np.zeros(8, dtype=np.int64)
        self._major_stride = np.zeros(8, dtype=np.int32)  # flat step of one major unit
        runs: dict[tuple[int, int], NDArray[np.int16]] = {}
        cones = self._table.reshape(8, self._nc, self._plane)
        # One major length at a time (not steep: major x, then steep: major y), so only one
        # group's boxes are held while its cones are swept (the build's peak scratch memory).
        # PERF: the build's buffers are made once and shared: every fresh buffer of a few MB is a
        # fresh mapping, its pages faulted in on first write (about 2 ms per 2 MB here)
        scratch = np.empty(0, dtype=np.int16)  # the cone sweeps' buffers, shared by every cone
        boxes = np.empty(4 * hp * wp, dtype=np.int16)  # both groups' stacked boxes, in turn
        for steep in (0, 1):
            major, minor = (wp, hp) if steep == 0 else (hp, wp)
            # the boxes of the four orientations of this major length, stacked [major][code][minor]
            box = boxes.reshape(major, 4, minor)
            for code in range(4 * steep, 4 * steep + 4):
                xneg, yneg = (code >> 1) & 1, code & 1
                v = nonfree  # v[minor, major] after the flips and the swap
                if xneg:
                    v = v[:, ::-1]
                if yneg:
                    v = v[::-1, :]
                if steep:
                    v = v.T
                v_t = np.ascontiguousarray(v.T)  # [major, minor]
                # the run along the major axis does not change when the minor axis is flipped
                # (yneg when not steep, xneg when steep): computed for 2 of each group's 4
                minor_flip = xneg if steep else yneg
                key = (steep, yneg if steep else xneg)
                if minor_flip:
                    run_t = runs.pop(key)[:, ::-1]
                else:
                    run_t = runs[key] = _run_major(v_t)
                _box_major(v_t, run_t, out=box[:, code & 3])
                self._offsets[code] = code * self._nc * self._plane
                self._major_stride[code] = v_t.shape[1]
            need = max([_sweep_elements(box.shape, q) for q in qs if q <= _CAP], default=0)
            if scratch.shape[0] < need:
                scratch = np.empty(need, dtype=np.int16)
            for i, q in enumerate(qs):
                # codes 4 steep .. 4 steep + 3, cone i: a (major, 4, minor) view of the table
                planes = cones[4 * steep:4 * steep + 4, i].reshape(4, major, minor)
                _cone_major(box, q, planes.transpose(1, 0, 2), scratch)
            del box
        # shared by every model (and, through a worker's map cache, every case) on this map: a
        # write would change later casts, so it fails instead (the workspace _ws stays writable)
        for a in (self._nonfree_flat, self._cone_offset_of_u, self._table, self._offsets,
                  self._major_stride):
            a.setflags(write=False)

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
        n = origins_xy.shape[0]
        b = bearings.shape[0]
        if reduce is not None and b == 0:
            return reduce(np.zeros((n, 0)))
        out = np.full((n, b), float(max_range_m)) if reduce is None else np.empty(n)
        if n == 0 or b == 0:
            return out
        res = self.resolution_m
        g = self.to_cells(origins_xy)
        x0 = np.floor(g[:, 0])
        y0 = np.floor(g[:, 1])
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
        per_chunk = max(1, _SETUP_CHUNK // b)  # follows from the bearings' count, in the key
        key = (bearings.tobytes(), reach)
        if self._tiles_key != key:
            self._tiles = {"rcb": tile_rows(reach * np.cos(bearings), per_chunk),
                           "rsb": tile_rows(reach * np.sin(bearings), per_chunk),
                           "p8": np.repeat(np.arange(per_chunk, dtype=np.intp) * 8, b)}
            for a in self._tiles.values():
                a.setflags(write=False)  # kept: read only
            self._tiles_key = key
        tiles = dict(self._tiles)
        if limit_m is not None:
            # a ray may stop once past its limit (in major steps: a step is >= one cell long)
            klim = np.minimum(np.floor(np.asarray(limit_m, dtype=np.float64) / res) + 2.0,
                              2.0**30).astype(np.int32)
            tiles["kp"] = tile_rows(klim, per_chunk)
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
        per_chunk = max(1, _SETUP_CHUNK // b)
        ws = self._workspace(nb, per_chunk * b)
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
        x0i = x0.astype(np.int64)
        y0i = y0.astype(np.int64)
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
                src.take(keep, out=cur[i][m:m2])
            np.add(keep, r0, out=cur[4][m:m2], casting="unsafe")  # ray id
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
                kfin.put(act, k_next)
                if n_done == m:
                    break
                keep = np.logical_not(done, out=done).nonzero()[0]
                m2 = keep.size
                for src, dst in zip(cur, alt, strict=True):
                    src[:m].take(keep, out=dst[:m2])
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
            n *= n
            r = np.multiply(kf, kf, out=out.reshape(-1)[r0:r1] if reduce is None
                            else rbuf[:r1 - r0])
            r += n
            np.sqrt(r, out=r)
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
              kp: NDArray[np.int32], act: NDArray[np.int32], k: NDArray[np.int32],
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
            ws["cap"] = cap
            ws["chunk"] = chunk
            for suffix in ("0", "1"):
                ws["base" + suffix] = np.empty(cap, dtype=np.int32)
                ws["sn" + suffix] = np.empty(cap, dtype=np.int32)
                ws["slope" + suffix] = np.empty(cap)
                ws["kp" + suffix] = np.empty(cap, dtype=np.int32)
                ws["act" + suffix] = np.empty(cap, dtype=np.int32)
                ws["k" + suffix] = np.empty(cap, dtype=np.int32)
            ws["slope_full"] = np.empty(cap)
            ws["kp_full"] = np.empty(cap, dtype=np.int32)
            ws["kfin"] = np.empty(cap, dtype=np.int32)
            ws["f"] = np.empty(cap)
            ws["nn"] = np.empty(cap, dtype=np.int32)
            ws["idx"] = np.empty(cap, dtype=np.int32)
            ws["idx64"] = np.empty(cap, dtype=np.intp)
            ws["skip"] = np.empty(cap, dtype=np.uint8)
            ws["kn"] = np.empty(cap, dtype=np.int32)
            ws["done"] = np.empty(cap, dtype=bool)
            c = chunk  # scratch for one chunk
            for name in ("c_base", "c_sn", "c_k0", "c_k1"):
                ws[name] = np.empty(c, dtype=np.int32)
            for name in ("s_dx", "s_dy", "s_t", "s_c", "s_s"):
                ws[name] = np.empty(c)
            ws["s_code"] = np.empty(c, dtype=np.uint8)
            ws["s_flag"] = np.empty(c, dtype=bool)
            ws["s_i1"] = np.empty(c, dtype=np.intp)
            ws["s_i2"] = np.empty(c, dtype=np.intp)
            ws["s_i32"] = np.empty(c, dtype=np.int32)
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
        adx = np.abs(dx, out=dx)
        ady = np.abs(dy, out=dy)
        np.greater(ady, adx, out=flag)
        # flat step of one major unit: the minor extent of the orientation's table
        np.multiply(u8, self._major_stride[4] - self._major_stride[0], out=sn)
        sn += self._major_stride[0]
        u8 += u8
        u8 += u8
        code |= u8
        dmaj = np.maximum(adx, ady, out=t)
        dmin = np.minimum(adx, ady, out=adx)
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
