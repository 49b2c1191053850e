"""Sum of a per-cell table over every particle's beam end points: the likelihood field's kernel.

The likelihood field's ``pz^3`` depends on the end point's cell only, so a beam costs one gather
from a table precomputed per cell, and the update is bound by the index arithmetic. This
kernel does that arithmetic at numpy's limit (``benchmarks/update_profile.py``: the sensor
stage at 2 000 particles x 60 beams went from 1.9 ms to about 0.55 ms of CPU time):

* float32 end points (half the bytes of float64, twice the SIMD lanes). The particle's grid
  position, ``cos``/``sin`` of its yaw and the beams' ``r cos b`` / ``r sin b`` are computed in
  float64 and rounded once; an end point then carries an error of about 1e-7 of its grid
  coordinate (1e-4 cells on a 1000-cell map), so a beam ending that close to a cell border may
  land in the neighbouring cell. The float64 reference (``_FieldLookup.flat_indices``, used with
  ``LikelihoodFieldModel.exact = True``) stays, and the tests compare both.
* both coordinates of all of a chunk's end points from one float32 matrix product, beams-major:
  ``(x; y) = A (2B x 4) @ (cos yaw; sin yaw; ox; oy) (4 x P)``; elementwise, the same took 8
  broadcast passes, 3x the time. The chunk keeps ``m n k = 2B x P x 4 < 2^19``: OpenBLAS
  (0.3.31 here) gives a product ``floor(m n k / 2^18)`` threads, so below ``2^19`` it runs on the
  calling thread (measured: 120 x 1092 x 4 single-threaded in 30 us, one column more on two
  threads in 98 us wall: a threaded call waits for a core when other jobs share the machine).
  The chunk was 2^18 (half): at 2 000 particles x 60 beams that was four chunks of the ~12
  calls below instead of two (the kernel 8-10 % faster at 2 000 and 10 000 particles in 400
  interleaved calls, the same sums bit for bit: every end point is computed alike).
* off-map end points without float clipping: the shifted coordinate (+1 for the padding ring) is
  truncated to int32 and read as uint32, so a negative one is >= 2^31; one unsigned minimum
  per axis then sends every off-map end point to the padding ring (either side of it holds the
  same off-map value), where the float64 reference clips them.
* the flat index gathered with ``take(mode="wrap")`` (indices are always in range; the wrap mode
  skips the bounds error path) into a float32 buffer, summed over beams in float32 (60 terms: a
  relative error near 1e-6, far below the weights' own noise).

Buffers are kept between calls (none is returned: each call's result is a new array).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
CHUNK_RAYS = 65536  # end points per chunk: 2 x 65536 x 4 = 2^19 (see above)
_MAX_CELLS = 2.0**29  # origin and range each: |x| < 2^30
_PLUS_MINUS = np.array([[1.0], [-1.0]])


class FieldSum:
    """``sum_beams table[cell(end point)]`` per particle for one padded map table layout."""

    def __init__(self, rows: int, cols: int) -> None:
        self.rows, self.cols = rows, cols
        self._bufs: dict[str, NDArray[Any]] = {}
        self._per_b: dict[int, NDArray[np.float32]] = {}  # per beam count: :meth:`_matrix`

    def _buffers(self, size: int) -> dict[str, NDArray[Any]]:
        bufs = self._bufs
        if bufs.get("xy", np.zeros(0)).size < 2 * size:
            # two blocks of 8 bytes per end point, each holding two stages of a chunk that
            # are not alive together (the float coordinates, then the flat indices; the int32
            # coordinates, then the gathered values): fewer cache lines to fetch when the
            # update starts with cold caches (another process ran in between)
            raw = np.empty(2 * size, dtype=np.float32), np.empty(2 * size, dtype=np.int32)
            bufs["xy"], bufs["ixy"] = raw
            bufs["idx"] = raw[0].view(np.intp)
            bufs["val"] = raw[1].view(np.float32)[:size]
            # the unsigned clip bounds of the x rows (cols + 1) and the y rows (rows + 1) as
            # full blocks: a minimum against a contiguous array runs 2x faster than against a
            # broadcast column (16 vs 29 us for 2 x 60 x 1 000 end points); as the two rows of
            # one (2, size) block, one minimum clips both halves of a chunk (one call less)
            bxy = bufs["bxy"] = np.empty((2, size), dtype=np.uint32)
            bxy[0], bxy[1] = self.cols + 1, self.rows + 1
        return bufs

    def _matrix(self, b: int) -> NDArray[np.float32]:
        """The ``(2B, 4)`` matrix A, its constant columns set (:meth:`sum_q` fills the others
        each call)."""
        a = self._per_b.get(b)
        if a is None:
            a = self._per_b[b] = np.zeros((2 * b, 4), dtype=np.float32)
            a[:b, 2] = a[b:, 3] = 1.0
        return a

    def q_buffer(self, n: int) -> NDArray[np.float32]:
        """A ``(4, n)`` float32 block for :meth:`sum_q`'s rows; reused by the next call (the
        caller fills it and passes it straight on)."""
        q = self._bufs.get("q")
        if q is None or q.shape[1] != n:
            q = self._bufs["q"] = np.empty((4, n), dtype=np.float32)
        return q

    def __call__(self, table32: NDArray[np.float32], origin_cells: F64, yaw_grid: F64,
                 range_cells: F64, bearings: F64,
                 cos_sin_yaw: tuple[F64, F64] | None = None) -> NDArray[np.float32]:
        """Per particle ``(N,)`` float32 sums.

        ``table32``: the padded table ((rows + 2) x (cols + 2), flat, float32); ``origin_cells``
        ``(N, 2)``: the laser's continuous grid position (col, row) per particle; ``yaw_grid``
        ``(N,)``: its yaw in the grid frame; ``range_cells``, ``bearings`` ``(B,)``: the used
        beams' readings in cells and bearings in the base frame; ``cos_sin_yaw``: cos and sin
        of ``yaw_grid`` when the caller has them.
        """
        n = origin_cells.shape[0]
        q = self.q_buffer(n)
        if cos_sin_yaw is None:
            cos_sin_yaw = np.cos(yaw_grid), np.sin(yaw_grid)
        q[0], q[1] = cos_sin_yaw
        q[2:] = np.clip(origin_cells + 1.0, -_MAX_CELLS, _MAX_CELLS).T  # +1: the padding ring
        return self.sum_q(table32, q, range_cells, bearings)

    def sum_q(self, table32: NDArray[np.float32], q: NDArray[np.float32], range_cells: F64,
              bearings: F64) -> NDArray[np.float32]:
        """:meth:`__call__` with the particles given as ``q (4, N)`` float32 rows: cos and sin of
        the grid-frame yaw, and the laser's grid position plus one (the padding ring), each
        within ``+-2^29`` cells (:data:`_MAX_CELLS`)."""
        n, b = q.shape[1], range_cells.shape[0]
        out = np.empty(n, dtype=np.float32)
        if n == 0 or b == 0:
            out[:] = 0.0
            return out
        # Bounded so that every end point stays within +-2^30 cells, where the int32 cast is
        # defined: anything beyond the bounds is off the map either way.
        r = np.minimum(range_cells, _MAX_CELLS)
        # (x; y) = A @ (cos yaw; sin yaw; ox; oy): x = ca c - sa s + ox, y = sa c + ca s + oy
        a = self._matrix(b)
        rcs = np.empty((2, b))  # rows ca = r cos(bearing), sa = r sin(bearing)
        np.cos(bearings, out=rcs[0])
        np.sin(bearings, out=rcs[1])
        rcs *= r
        a[:b, :2].T[...] = rcs * _PLUS_MINUS  # columns ca, -sa (exact: a sign)
        a[b:, :2].T[...] = rcs[::-1]  # columns sa, ca
        p = max(1, min(n, CHUNK_RAYS // b))
        bufs = self._buffers(b * p)
        width = np.uint32(self.cols + 2)
        with np.errstate(invalid="ignore"):  # a NaN coordinate casts to some off-map index
            for lo in range(0, n, p):
                hi = min(n, lo + p)
                m = b * (hi - lo)
                xy = bufs["xy"][:2 * m].reshape(2 * b, hi - lo)
                np.matmul(a, q[:, lo:hi], out=xy)
                # truncation == floor on the map side (>= 0); read as uint32, a negative value
                # is >= 2^31 and clips to the far side of the padding ring
                ixy = bufs["ixy"][:2 * m].reshape(2 * b, hi - lo)
                np.copyto(ixy, xy, casting="unsafe")
                u = ixy.view(np.uint32)
                u2 = u.reshape(2, m)  # the x rows' block, then the y rows'
                np.minimum(u2, bufs["bxy"][:, :m], out=u2)
                ux, uy = u[:b], u[b:]
                uy *= width
                uy += ux
                idx = bufs["idx"][:m].reshape(b, hi - lo)
                np.copyto(idx, uy)
                val = bufs["val"][:m].reshape(b, hi - lo)
                table32.take(idx, out=val, mode="wrap")  # (the method: no Python wrapper)
                np.add.reduce(val, axis=0, out=out[lo:hi])
        return out
