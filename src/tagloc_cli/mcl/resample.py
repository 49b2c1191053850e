"""Systematic (low-variance) resampling in O(N), vectorized.

nav2's ``pf_update_resample`` draws each new particle with its own uniform number and a linear
scan of the cumulative weights (quadratic in N; 3.8 s at 100 000 particles). Here one uniform
offset ``u`` places ``n`` equally spaced pointers ``(u + j) / n`` on the cumulative weights, and
particle ``i`` is copied ``ceil(n C_i - u) - ceil(n C_{i-1} - u)`` times: an O(N + n) count and
one ``np.repeat``. Each particle's expected number of copies is ``n w_i`` (unbiased) with the
lowest variance of the usual schemes.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray


def systematic_counts(weights: NDArray[np.float64], n: int, rng: np.random.Generator
                      ) -> NDArray[np.int64]:
    """How many copies of each particle a systematic draw of ``n`` makes (sums to ``n``)."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or w.size == 0:
        raise ValueError("weights must be a non-empty 1-D array")
    if n <= 0:
        return np.zeros(w.size, dtype=np.int64)
    cum = w.cumsum()
    total = cum[-1]
    if not math.isfinite(total) or total <= 0.0:  # (math: no numpy scalar call, ~1 us)
        raise ValueError("weights must have a positive, finite sum")
    scaled = np.multiply(cum, n / total, out=cum)  # in place: the same bits, two passes less
    scaled[-1] = n  # no drift: the last pointer always lands inside
    u = rng.random()
    scaled -= u
    edges = np.ceil(scaled, out=scaled).astype(np.int64)
    # np.clip and np.diff(prepend=0), without their Python wrappers (a third of the cost at 2000)
    np.maximum(edges, 0, out=edges)
    np.minimum(edges, n, out=edges)
    counts = np.empty_like(edges)
    counts[0] = edges[0]
    np.subtract(edges[1:], edges[:-1], out=counts[1:])
    return counts


def systematic_resample(weights: NDArray[np.float64], n: int, rng: np.random.Generator
                        ) -> NDArray[np.int64]:
    """Indices of ``n`` particles drawn systematically, in particle order."""
    counts = systematic_counts(weights, n, rng)
    return np.arange(counts.size, dtype=np.int64).repeat(counts)
