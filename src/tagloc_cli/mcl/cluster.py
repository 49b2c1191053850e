"""Clusters of particles as nav2 forms them (pf_kdtree.c ``pf_kdtree_cluster``): occupied histogram
bins that touch (26-neighbourhood in x, y, yaw) belong to one cluster.

Bins are few (at most one per particle), so a vectorized neighbour lookup (a dense grid, or
sorted keys + searchsorted) and hooking with pointer jumping replace nav2's recursive flood fill.
DEPARTURE: yaw bins wrap around (-pi and +pi touch); nav2 never wraps because its yaws are not
wrapped either.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.mcl.kld import bin_columns, dense_bins, n_yaw_bins, pack_bins

# the 26 neighbour offsets (dx, dy, dyaw) of a bin
_NEIGHBOURS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                        if (a, b, c) != (0, 0, 0)], dtype=np.int64)


Inverse = Callable[[], NDArray[np.int64]]


def _bin_graph(ix: NDArray[np.int64], iy: NDArray[np.int64], ia: NDArray[np.int64], nyaw: int,
               box: tuple[int, int, int, int] | None = None
               ) -> tuple[int, Inverse, NDArray[np.int64], NDArray[np.int64]]:
    """The occupied bins as a graph: their count ``k``, each particle's bin (0 .. k-1, in the
    order of the packed keys) as a function that computes it (PERF: only a cloud of several
    clusters needs it, ~6 us at 2 000 particles), and the edges ``src -> dst`` between
    touching bins; ``box``: ``(min ix, max ix, min iy, max iy)`` when the caller has them.

    PERF: when the occupied box of bins is small (the usual case: a cloud a few metres wide),
    an occupancy grid over it (``kld.dense_bins``, padded by one bin in x and y) replaces
    np.unique's sort and the neighbour search by sorted keys: its flat index orders bins as the
    packed keys do (x, then y, then yaw), so bins, edges and labels are the same.
    """
    dense = dense_bins(ix, iy, ia, nyaw, box)
    if dense is None:
        return _sorted_bin_graph(ix, iy, ia, nyaw)
    flat, cells, ey = dense
    occupied = np.zeros(cells, dtype=bool)
    occupied[flat] = True
    cells_used = occupied.nonzero()[0]
    k = cells_used.size
    if k == 1:
        return 1, lambda: np.zeros(flat.size, dtype=np.int64), _NO_EDGES, _NO_EDGES
    rank = np.full(cells, -1, dtype=np.int32)  # int32: a 4-byte grid (k < 2^31 bins)
    rank[cells_used] = np.arange(k, dtype=np.int32)
    # neighbour (dx, dy, dyaw) of a bin with yaw bin a: its (x, y) block shifted by
    # (dx ey + dy) nyaw, yaw a + dyaw wrapped; as a flat offset that depends on a only, so one
    # (nyaw, 26) table gives every bin's 26 neighbours with a gather and an add
    nb = _neighbour_steps(ey, nyaw)[cells_used % nyaw]
    nb += cells_used[:, None]
    nbr = rank[nb.ravel()]
    found = (nbr >= 0).nonzero()[0]
    return (k, lambda: rank.take(flat).astype(np.int64), found // _NEIGHBOURS.shape[0],
            nbr[found].astype(np.int64))


_NO_EDGES = np.zeros(0, dtype=np.int64)
_NO_EDGES.flags.writeable = False


@functools.lru_cache(maxsize=64)
def _neighbour_steps(ey: int, nyaw: int) -> NDArray[np.int64]:
    """The (nyaw, 26) flat offsets of :func:`_bin_graph`'s neighbours (read-only), per grid
    shape: the same few shapes recur from update to update (7 numpy calls saved each time)."""
    a = np.arange(nyaw)[:, None]
    step = (_NEIGHBOURS[:, 0] * ey + _NEIGHBOURS[:, 1]) * nyaw + (a + _NEIGHBOURS[:, 2]) % nyaw - a
    step.flags.writeable = False
    return step


def _sorted_bin_graph(ix: NDArray[np.int64], iy: NDArray[np.int64], ia: NDArray[np.int64],
                      nyaw: int) -> tuple[int, Inverse, NDArray[np.int64], NDArray[np.int64]]:
    """:func:`_bin_graph` for any spread: sorted packed keys, neighbours by binary search."""
    bins = np.stack([ix, iy, ia], axis=-1)
    uniq, first, inverse = np.unique(pack_bins(bins), return_index=True, return_inverse=True)
    inv = inverse.reshape(-1)
    k = uniq.size
    if k == 1:
        return 1, lambda: inv, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ub = bins[first]  # bin triple of each unique key
    # all 26 neighbours of every occupied bin at once: (k, 26, 3)
    nb = ub[:, None, :] + _NEIGHBOURS[None, :, :]
    nb[..., 2] %= nyaw
    nk = pack_bins(nb).ravel()
    pos = np.minimum(np.searchsorted(uniq, nk), k - 1)
    found = np.flatnonzero(uniq[pos] == nk)
    return k, lambda: inv, found // _NEIGHBOURS.shape[0], pos[found]


def _component_roots(k: int, src: NDArray[np.int64], dst: NDArray[np.int64]) -> NDArray[np.int64]:
    """Each bin's root: the smallest bin of its connected component (edges ``src -> dst``).

    Hooking with pointer jumping (Shiloach-Vishkin): every edge whose ends have different roots
    hangs the larger root under the smaller one, then every bin jumps to its root. A
    component's smallest bin is never hung under another (no smaller root reaches it), so it
    ends as the root of them all: the labels of min-label propagation, in O(log k) rounds
    instead of one per bin of the component's diameter (15 rounds, 5.7 ms, on a 3 m wide cloud
    of 10 000 particles; benchmarks/kld_cluster_speed.py).
    """
    parent = np.arange(k, dtype=np.int64)
    one_way = src < dst  # the edges come in both directions; hooking needs one
    src, dst = src[one_way], dst[one_way]
    while src.size:
        pu, pv = parent[src], parent[dst]
        lo = np.minimum(pu, pv)
        hi = np.maximum(pu, pv, out=pu)
        apart = lo != hi
        if not apart.any():
            break
        src, dst = src[apart], dst[apart]  # an edge within one tree stays so: dropped
        np.minimum.at(parent, hi[apart], lo[apart])
        while True:  # pointer jumping
            jumped = parent[parent]
            if (jumped == parent).all():
                break
            parent = jumped
    return parent


def _chained(k: int, src: NDArray[np.int64], dst: NDArray[np.int64]) -> bool:
    """True when every bin but the first touches a lower one, or every bin but the last a higher
    one (edges ``src -> dst`` in both directions): then every bin reaches the first (the last),
    so the bins form one cluster. False says nothing.

    PERF: ~8 calls where :func:`_component_roots`' hooking rounds take ~30 (35 of 42 spread
    estimates at 2 000 particles in benchmarks/update_profile.py, all of beam_tempered's, are
    decided here). Exact: a sufficient test only.
    """
    down = src > dst
    low = np.zeros(k, dtype=bool)
    low[src[down]] = True
    if low[1:].all():
        return True
    high = low  # (reused: every bin is written below)
    high[:] = False
    high[dst[down]] = True
    return bool(high[:-1].all())


def cluster_labels(poses: NDArray[np.float64], bin_xy_m: float, bin_yaw_rad: float,
                   cols: tuple[NDArray[np.int64], ...] | None = None
                   ) -> tuple[NDArray[np.int64], int]:
    """Cluster label of every particle (0 .. n_clusters-1) and the number of clusters;
    ``cols``: the poses' ``kld.bin_columns`` when the caller has them."""
    n = poses.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64), 0
    nyaw = n_yaw_bins(bin_yaw_rad)
    ix, iy, ia = bin_columns(poses, bin_xy_m, bin_yaw_rad) if cols is None else cols
    # PERF: bins at most one step apart on every axis all touch each other: one cluster, without
    # the graph (a converged cloud: 107 of the 266 estimates of a fused replay of corridor_low).
    # No subtraction: a NaN pose's bin is -2^63, and max - min would wrap round to pass the test.
    # (ufunc reductions: the ndarray methods' Python wrappers cost ~1 us a call)
    lo, hi = np.minimum.reduce, np.maximum.reduce
    box = int(lo(ix)), int(hi(ix)), int(lo(iy)), int(hi(iy))
    if box[1] <= box[0] + 1 and box[3] <= box[2] + 1 and int(hi(ia)) <= int(lo(ia)) + 1:
        return np.zeros(n, dtype=np.int64), 1
    # k >= 2: one bin passed the test above; the box's extremes are dense_bins' (4 passes less)
    k, inverse, src, dst = _bin_graph(ix, iy, ia, nyaw, box)
    if _chained(k, src, dst):
        return np.zeros(n, dtype=np.int64), 1
    labels = _component_roots(k, src, dst)
    if not labels.any():  # one cluster (every bin's root is bin 0)
        return np.zeros(n, dtype=np.int64), 1
    # renumber 0..c-1 in order of the roots (each root is its own label, the smallest bin of
    # its cluster): a label's number is the count of roots below it
    is_root = labels == np.arange(k)
    number = np.cumsum(is_root) - 1
    return number[labels][inverse()], int(number[-1] + 1)
