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

from tagloc_cli.mcl.kld import bin_columns, dense_bins, n_yaw_bins, pack_bins

# the 26 neighbour offsets (dx, dy, dyaw) of a bin
_NEIGHBOURS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                        if (a, b, c) != (0, 0, 0)], dtype=np.int64)


def _bin_graph(ix: NDArray[np.int64], iy: NDArray[np.int64], ia: NDArray[np.int64], nyaw: int
               ) -> tuple[int, NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """The occupied bins as a graph: their count ``k``, each particle's bin (0 .. k-1, in the
    order of the packed keys), and the edges ``src -> dst`` between touching bins.

    PERF: when the occupied box of bins is small (the usual case: a cloud a few metres wide),
    an occupancy grid over it (``kld.dense_bins``, padded by one bin in x and y) replaces
    np.unique's sort and the neighbour search by sorted keys: its flat index orders bins as the
    packed keys do (x, then y, then yaw), so bins, edges and labels are the same.
    """
    dense = dense_bins(ix, iy, ia, nyaw)
    if dense is None:
        return _sorted_bin_graph(ix, iy, ia, nyaw)
    flat, cells, ey = dense
    occupied = np.zeros(cells, dtype=bool)
    occupied[flat] = True
    cells_used = np.flatnonzero(occupied)
    k = cells_used.size
    if k == 1:
        return 1, np.zeros(flat.size, dtype=np.int64), _NO_EDGES, _NO_EDGES
    rank = np.full(cells, -1, dtype=np.int64)
    rank[cells_used] = np.arange(k)
    inverse = rank[flat]
    xy_cell, yaw = np.divmod(cells_used, nyaw)
    # neighbour (dx, dy, dyaw): same (x, y) block shifted by (dx ey + dy) nyaw, yaw wrapped
    off = ((_NEIGHBOURS[:, 0] * ey + _NEIGHBOURS[:, 1]) * nyaw)[None, :]
    nb_yaw = yaw[:, None] + _NEIGHBOURS[None, :, 2]
    nb_yaw %= nyaw
    nb = (xy_cell * nyaw)[:, None] + off
    nb += nb_yaw
    nbr = rank[nb.ravel()]
    found = np.flatnonzero(nbr >= 0)
    return k, inverse, found // _NEIGHBOURS.shape[0], nbr[found]


_NO_EDGES = np.zeros(0, dtype=np.int64)
_NO_EDGES.flags.writeable = False


def _sorted_bin_graph(ix: NDArray[np.int64], iy: NDArray[np.int64], ia: NDArray[np.int64],
                      nyaw: int) -> tuple[int, NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """:func:`_bin_graph` for any spread: sorted packed keys, neighbours by binary search."""
    bins = np.stack([ix, iy, ia], axis=-1)
    uniq, first, inverse = np.unique(pack_bins(bins), return_index=True, return_inverse=True)
    k = uniq.size
    if k == 1:
        return 1, inverse.reshape(-1), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ub = bins[first]  # bin triple of each unique key
    # all 26 neighbours of every occupied bin at once: (k, 26, 3)
    nb = ub[:, None, :] + _NEIGHBOURS[None, :, :]
    nb[..., 2] %= nyaw
    nk = pack_bins(nb).ravel()
    pos = np.minimum(np.searchsorted(uniq, nk), k - 1)
    found = np.flatnonzero(uniq[pos] == nk)
    return k, inverse.reshape(-1), found // _NEIGHBOURS.shape[0], pos[found]


def cluster_labels(poses: NDArray[np.float64], bin_xy_m: float, bin_yaw_rad: float
                   ) -> tuple[NDArray[np.int64], int]:
    """Cluster label of every particle (0 .. n_clusters-1) and the number of clusters."""
    n = poses.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64), 0
    nyaw = n_yaw_bins(bin_yaw_rad)
    k, inverse, src, dst = _bin_graph(*bin_columns(poses, bin_xy_m, bin_yaw_rad), nyaw)
    if k == 1:
        return np.zeros(n, dtype=np.int64), 1
    labels = np.arange(k, dtype=np.int64)
    while src.size:
        new = labels.copy()
        np.minimum.at(new, src, labels[dst])
        while True:  # pointer jumping
            jumped = new[new]
            if (jumped == new).all():
                break
            new = jumped
        if (new == labels).all():
            break
        labels = new
    if not labels.any():  # one cluster (every bin's root is bin 0)
        return np.zeros(n, dtype=np.int64), 1
    # renumber 0..c-1 in order of the roots (each root is its own label, the smallest bin of
    # its cluster): a label's number is the count of roots below it
    is_root = labels == np.arange(k)
    number = np.cumsum(is_root) - 1
    return number[labels][inverse], int(number[-1] + 1)
