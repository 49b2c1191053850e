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

from tagloc_cli.mcl.kld import bin_indices, n_yaw_bins, pack_bins

# the 26 neighbour offsets (dx, dy, dyaw) of a bin
_NEIGHBOURS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                        if (a, b, c) != (0, 0, 0)], dtype=np.int64)


def cluster_labels(poses: NDArray[np.float64], bin_xy_m: float, bin_yaw_rad: float
                   ) -> tuple[NDArray[np.int64], int]:
    """Cluster label of every particle (0 .. n_clusters-1) and the number of clusters."""
    n = poses.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64), 0
    bins = bin_indices(poses, bin_xy_m, bin_yaw_rad)
    keys = pack_bins(bins)
    uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    k = uniq.size
    ub = bins[first]  # bin triple of each unique key
    if k == 1:
        return np.zeros(n, dtype=np.int64), 1
    nyaw = n_yaw_bins(bin_yaw_rad)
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
    return dense[inverse.reshape(-1)].astype(np.int64), int(roots.size)
