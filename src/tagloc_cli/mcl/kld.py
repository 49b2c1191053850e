"""KLD-sampling: the sample count bound of Fox (2003), as nav2's ``pf_resample_limit`` (pf.c),
and the histogram bins it counts (pf_kdtree.c: 0.5 m x 0.5 m x 10 degrees by default)."""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli.geometry import wrap_angle

_OFF = 1 << 20  # bin offsets so negative x/y bins pack into one non-negative int64 key


def kld_limit(k: ArrayLike, pf_err: float, pf_z: float, min_particles: int,
              max_particles: int) -> NDArray[np.int64]:
    """Particles needed with ``k`` occupied bins, clamped to [min, max]; vectorized over ``k``.

    nav2: n = ceil((k - 1) / (2 err) * (1 - 2 / (9 (k - 1)) + sqrt(2 / (9 (k - 1))) z)^3), and
    max_particles when k <= 1. nav2 passes its ``pf_z`` parameter (0.99 by default) as ``z``
    itself, not as a probability; we do the same so that nav2 values behave alike.
    """
    kk = np.asarray(k, dtype=np.float64)
    km1 = np.maximum(kk - 1.0, 1.0)
    b = 2.0 / (9.0 * km1)
    x = 1.0 - b + np.sqrt(b) * pf_z
    n = np.ceil(km1 / (2.0 * pf_err) * x * x * x)
    n = np.clip(n, min_particles, max_particles)
    n = np.where(kk <= 1.0, max_particles, n)
    return n.astype(np.int64)


@functools.lru_cache(maxsize=16)
def _limit_table(size: int, pf_err: float, pf_z: float, min_particles: int,
                 max_particles: int) -> NDArray[np.int64]:
    """``kld_limit(arange(size), ...)``, read-only, kept per (size, parameters): every update of
    a run asks for the same table (size: max_particles + 1). kld_limit is
    elementwise, so a longer table holds the same values. PERF: ~10 numpy calls (np.clip's
    wrapper among them) an update, 50-60 us in a replay of aces."""
    table = kld_limit(np.arange(size), pf_err, pf_z, min_particles, max_particles)
    table.flags.writeable = False
    return table


def _cut(k_n: NDArray[np.int64], pf_err: float, pf_z: float, min_particles: int, max_particles: int) -> int:
    """nav2's stop: the first draw n (1 .. m) with n > kld_limit(k_n), k_n the bins the first n
    draws fill (m when none). The limits come from the kept table for bin counts 0 .. m (k_n <=
    m): one table size for every m up to max_particles (a resampling's prefixes and its whole
    set), not ~10 passes over m."""
    m = k_n.size
    limits = _limit_table(max(m, max_particles) + 1, pf_err, pf_z, min_particles, max_particles)
    stop = np.flatnonzero(np.arange(1, m + 1) > limits[k_n])
    return int(stop[0] + 1) if stop.size else m


def n_yaw_bins(bin_yaw_rad: float) -> int:
    return max(1, math.ceil(2.0 * math.pi / bin_yaw_rad - 1e-9))


def bin_indices(poses: NDArray[np.float64], bin_xy_m: float, bin_yaw_rad: float
                ) -> NDArray[np.int64]:
    """``(N, 3)`` integer bins: floor(x / bin), floor(y / bin), yaw bin in [0, n_yaw).

    nav2 bins yaw as floor(yaw / size) of unwrapped angles; our yaws are wrapped, and the yaw bin
    counts from -pi so that bins tile the circle (with 10 degrees the boundaries are nav2's).
    """
    return np.stack(bin_columns(poses, bin_xy_m, bin_yaw_rad), axis=-1)


def bin_columns(poses: NDArray[np.float64], bin_xy_m: float, bin_yaw_rad: float,
                wrapped_yaw: NDArray[np.float64] | None = None
                ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """:func:`bin_indices` as three contiguous columns (x, y, yaw bins); ``wrapped_yaw``: the
    caller's ``wrap_angle(poses[:, 2])`` when it has it (not modified).

    PERF: x, y and the shifted yaw are floored and cast together, as one (3, N) block (the
    same operations on each element as column by column, in fewer numpy calls).
    """
    p = np.asarray(poses, dtype=np.float64)
    nyaw = n_yaw_bins(bin_yaw_rad)
    block = np.empty((3, p.shape[0]))
    np.divide(p[:, :2].T, bin_xy_m, out=block[:2])
    np.add(wrap_angle(p[:, 2]) if wrapped_yaw is None else wrapped_yaw, math.pi, out=block[2])
    block[2] /= bin_yaw_rad
    np.floor(block, out=block)
    bins = block.astype(np.int64)
    ia = bins[2]
    np.maximum(ia, 0, out=ia)  # np.clip's bounds, without its Python wrapper
    np.minimum(ia, nyaw - 1, out=ia)
    return bins[0], bins[1], ia


# a dense (x, y, yaw) bin grid up to this many cells per particle (plus a constant) replaces
# sorting the bins' packed keys: a grid cell costs a few ns (filled, paged in), an occupied bin
# on the sorted path a few us (measured: benchmarks/kld_cluster_speed.py, a 3 m wide cloud of
# 2 000 particles in a 90 000-cell box took 6 ms sorted); the int32 grids stay a few MB
DENSE_CELLS_PER_PARTICLE = 64
DENSE_CELLS_MIN = 1 << 18


def dense_bins(ix: NDArray[np.int64], iy: NDArray[np.int64], ia: NDArray[np.int64], nyaw: int,
               box: tuple[int, int, int, int] | None = None
               ) -> tuple[NDArray[np.int64], int, int] | None:
    """Each particle's cell in a dense grid over the occupied box of bins, padded by one bin in
    x and y: ``(flat, cells, ey)`` (flat = ((x - x0 + 1) ey + y - y0 + 1) nyaw + yaw, so flat
    indices order bins as the packed keys do: x, then y, then yaw); None when the box is too
    large for a dense grid (:data:`DENSE_CELLS_PER_PARTICLE`). ``box``: ``(min ix, max ix,
    min iy, max iy)`` when the caller has them."""
    x0, x1, y0, y1 = ((int(ix.min()), int(ix.max()), int(iy.min()), int(iy.max()))
                      if box is None else box)
    ex, ey = x1 - x0 + 3, y1 - y0 + 3  # +2: the padding
    cells = ex * ey * nyaw
    if cells > max(DENSE_CELLS_MIN, DENSE_CELLS_PER_PARTICLE * ix.shape[0]):
        return None
    flat = ix - (x0 - 1)
    flat *= ey
    flat += iy
    flat -= y0 - 1
    flat *= nyaw
    flat += ia
    return flat, cells, ey


def pack_bins(bins: NDArray[np.int64]) -> NDArray[np.int64]:
    """One int64 key per bin triple (x, y within +-2^20 bins; yaw < 2^20)."""
    ix = np.clip(bins[..., 0] + _OFF, 0, 2 * _OFF - 1)
    iy = np.clip(bins[..., 1] + _OFF, 0, 2 * _OFF - 1)
    return (ix << 42) | (iy << 21) | bins[..., 2]


def bin_keys(poses: NDArray[np.float64], bin_xy_m: float, bin_yaw_rad: float) -> NDArray[np.int64]:
    return pack_bins(bin_indices(poses, bin_xy_m, bin_yaw_rad))


def kld_cut(keys_in_draw_order: NDArray[np.int64], pf_err: float, pf_z: float,
            min_particles: int, max_particles: int) -> int:
    """How many of the drawn candidates nav2's loop would keep.

    nav2 inserts draws one by one and stops after draw ``n`` as soon as ``n > limit(k_n)``, with
    ``k_n`` the number of distinct bins among the first ``n`` draws. Vectorized: the first
    occurrence of each key marks where ``k`` grows; a cumulative sum gives every ``k_n``.
    """
    m = keys_in_draw_order.size
    if m == 0:
        return 0
    if min_particles >= max_particles:
        return min(m, max_particles)
    _, first = np.unique(keys_in_draw_order, return_index=True)
    grows = np.zeros(m, dtype=np.int64)
    grows[first] = 1
    k_n = np.cumsum(grows)
    return _cut(k_n, pf_err, pf_z, min_particles, max_particles)


def _box_keys(ix: NDArray[np.int64], iy: NDArray[np.int64], ia: NDArray[np.int64]
              ) -> NDArray[np.int64]:
    """One int64 key per bin triple, distinct for distinct bins wherever they are: x and y are
    counted from the box's corner (pack_bins clips bins beyond +-2^20, 524 km at 0.5 m, merging
    them, where the dense grid and nav2's tree keep them apart), and replaced by their ranks
    when the box is wider than a key's 21 bits. Within +-2^20 the same count as pack_bins'."""
    x = ix - ix.min()
    y = iy - iy.min()
    if int(x.max()) >= 2 * _OFF:
        x = np.unique(ix, return_inverse=True)[1].reshape(-1)
    if int(y.max()) >= 2 * _OFF:
        y = np.unique(iy, return_inverse=True)[1].reshape(-1)
    x <<= 42
    y <<= 21
    x |= y
    x |= ia
    return x


def kld_keep(poses_in_draw_order: NDArray[np.float64], bin_xy_m: float, bin_yaw_rad: float,
             pf_err: float, pf_z: float, min_particles: int, max_particles: int,
             cols: tuple[NDArray[np.int64], ...] | None = None) -> int:
    """``kld_cut(bin_keys(poses, ...), ...)``, the same count with less work (``cols``: the
    poses' :func:`bin_columns` when the caller has them). Departure: bins beyond +-2^20 (which
    bin_keys clips together) are counted one by one, as nav2 does, on both paths below.

    PERF: when the candidates' bins fit a dense grid (:func:`dense_bins`), the first draw of each
    bin is found by a minimum over the draw numbers per cell instead of np.unique's sort, and the
    limit is computed once per bin count (k takes at most as many values as there are bins), not
    once per draw.
    """
    m = poses_in_draw_order.shape[0]
    if m == 0:
        return 0
    if min_particles >= max_particles:
        return min(m, max_particles)
    if cols is None:
        cols = bin_columns(poses_in_draw_order, bin_xy_m, bin_yaw_rad)
    ix, iy, ia = cols
    dense = dense_bins(ix, iy, ia, n_yaw_bins(bin_yaw_rad))
    if dense is None:
        return kld_cut(_box_keys(ix, iy, ia), pf_err, pf_z, min_particles, max_particles)
    flat, cells, _ = dense
    draw = np.arange(m, dtype=np.int32)  # int32: a 4-byte grid (m < 2^31 draws)
    first = np.full(cells, m, dtype=np.int32)
    np.minimum.at(first, flat, draw)
    grows = first[flat] == draw  # draw i is the first in its bin
    k_n = np.cumsum(grows)
    return _cut(k_n, pf_err, pf_z, min_particles, max_particles)
