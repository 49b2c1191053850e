"""Clusters of particles as nav2 forms them (pf_kdtree.c ``pf_kdtree_cluster``): occupied histogram
bins that touch (26-neighbourhood in x, y, yaw) belong to one cluster.

Bins are few (at most one per particle), so a vectorized neighbour lookup (sorted keys +
searchsorted) and min-label propagation with pointer jumping replace nav2's recursive flood fill.
DEPARTURE: yaw bins wrap around (-pi and +pi touch); nav2 never wraps because its yaws are not
wrapped either.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.mcl.kld import bin_columns, n_yaw_bins, pack_bins

# the 26 neighbour offsets (dx, dy, dyaw) of a bin
_NEIGHBOURS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                        if (a, b, c) != (0, 0, 0)], dtype=np.int64)


# a dense (x, y, yaw) bin grid up to this many cells per particle (plus a constant) replaces
# the sort of np.unique
_DENSE_CELLS_PER_PARTICLE = 8
_DENSE_CELLS_MIN = 1 << 16


def _unique_bins(ix: NDArray[np.int64], iy: NDArray[np.int64], ia: NDArray[np.int64], nyaw: int
                 ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Sorted unique packed keys of the bins ``(ix, iy, ia)``, their bin triples ``(k, 3)`` and
    each particle's index into them: ``np.unique(pack_bins(bins), return_inverse=True)``.

    PERF: when the occupied box of bins is small (the usual case: a cloud a few metres wide),
    an occupancy grid over it replaces the sort (9 ms at 10^5 particles): its flat index orders
    bins as the packed keys do (x, then y, then yaw), so the result is the same.
    """
    x0, y0 = int(ix.min()), int(iy.min())
    ex, ey = int(ix.max()) - x0 + 1, int(iy.max()) - y0 + 1
    cells = ex * ey * nyaw
    if cells > max(_DENSE_CELLS_MIN, _DENSE_CELLS_PER_PARTICLE * ix.shape[0]):
        bins = np.stack([ix, iy, ia], axis=-1)
        uniq, first, inverse = np.unique(pack_bins(bins), return_index=True, return_inverse=True)
        return uniq, bins[first], inverse.reshape(-1)
    flat = ix - x0
    flat *= ey
    flat += iy
    flat -= y0
    flat *= nyaw
    flat += ia
    occupied = np.zeros(cells, dtype=bool)
    occupied[flat] = True
    cells_used = np.flatnonzero(occupied)
    rank = np.empty(cells, dtype=np.int64)
    rank[cells_used] = np.arange(cells_used.size)
    ub = np.empty((cells_used.size, 3), dtype=np.int64)
    rest, ub[:, 2] = np.divmod(cells_used, nyaw)
    ub[:, 0], ub[:, 1] = np.divmod(rest, ey)
    ub[:, 0] += x0
    ub[:, 1] += y0
    return pack_bins(ub), ub, rank[flat]


def cluster_labels(poses: NDArray[np.float64], bin_xy_m: float, bin_yaw_rad: float
                   ) -> tuple[NDArray[np.int64], int]:
    """Cluster label of every particle (0 .. n_clusters-1) and the number of clusters."""
    n = poses.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64), 0
    nyaw = n_yaw_bins(bin_yaw_rad)
    uniq, ub, inverse = _unique_bins(*bin_columns(poses, bin_xy_m, bin_yaw_rad), nyaw)
    k = uniq.size
    if k == 1:
        return np.zeros(n, dtype=np.int64), 1
    # all 26 neighbours of every occupied bin at once: (k, 26, 3)
    nb = ub[:, None, :] + _NEIGHBOURS[None, :, :]
    nb[..., 2] %= nyaw
    nk = pack_bins(nb).ravel()
    pos = np.minimum(np.searchsorted(uniq, nk), k - 1)
    found = np.flatnonzero(uniq[pos] == nk)
    src = found // _NEIGHBOURS.shape[0]
    dst = pos[found]
    labels = np.arange(k, dtype=np.int64)
    while src.size:
        new = labels.copy()
        np.minimum.at(new, src, labels[dst])
        while True:  # pointer jumping
            jumped = new[new]
            if np.array_equal(jumped, new):
                break
            new = jumped
        if np.array_equal(new, labels):
            break
        labels = new
    # renumber 0..c-1 in order of first appearance of the root
    roots, dense = np.unique(labels, return_inverse=True)
    return dense[inverse].astype(np.int64), int(roots.size)
