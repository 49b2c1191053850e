"""Timed samples at query stamps: the bracketing rule, stamp order of recorded samples, planar
interpolation (the evaluation's association and the tag survey's robot poses share them)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli import geometry

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True)
class StampBracket:
    """Where each query stamp falls among increasing sample stamps (:func:`bracket_stamps`).

    All arrays are ``(Q,)``. ``lo`` is the last sample at or before the query (0 when there is
    none), ``hi`` the sample after it (``lo`` itself at the last sample); ``frac`` is the
    query's fraction of the way from ``lo`` to ``hi``, 0 for exact and invalid queries. Every
    query is exactly one of ``valid``, ``before``, ``after`` or ``in_gap``."""

    lo: I64
    hi: I64
    frac: F64
    exact: NDArray[np.bool_]
    valid: NDArray[np.bool_]
    before: NDArray[np.bool_]
    after: NDArray[np.bool_]
    in_gap: NDArray[np.bool_]


def bracket_stamps(sample_ns: ArrayLike, query_ns: ArrayLike, max_gap_ns: int) -> StampBracket:
    """The one rule for interpolating timed samples at query stamps: a query is valid when it
    equals a sample stamp, or when a sample exists on each side and those two are at most
    ``max_gap_ns`` apart. Before the first or after the last sample, or inside a longer gap,
    nothing is known (interpolating across a gap would invent the data there).

    Vectorised with ``np.searchsorted`` (no Python loop); the evaluation's association with
    ground truth and the tag survey's robot poses both use it."""
    g = np.asarray(sample_ns, dtype=np.int64).reshape(-1)
    t = np.asarray(query_ns, dtype=np.int64).reshape(-1)
    if g.size == 0:
        none = np.zeros(t.size, dtype=bool)
        zeros = np.zeros(t.size, dtype=np.int64)
        return StampBracket(zeros, zeros, np.zeros(t.size), none, none, ~none, none, none)
    # i: last sample at or before t (-1 when t is before all of them).
    i = np.searchsorted(g, t, side="right") - 1
    before = i < 0
    lo = np.clip(i, 0, g.size - 1)
    exact = ~before & (g[lo] == t)
    hi = np.minimum(lo + 1, g.size - 1)
    after = ~before & ~exact & (lo == g.size - 1)
    inside = ~before & ~exact & ~after
    gap = g[hi] - g[lo]
    bridged = inside & (gap <= max_gap_ns)
    valid = exact | bridged
    frac = np.where(exact | ~valid, 0.0, (t - g[lo]) / np.where(gap > 0, gap, 1).astype(np.float64))
    return StampBracket(lo, hi, frac, exact, valid, before, after, inside & ~bridged)


def sort_by_stamp(stamps_ns: ArrayLike, values: NDArray[np.float64]) -> tuple[I64, NDArray[np.float64]]:
    """Samples in stamp order, the first of equal stamps kept: messages may be recorded out of
    header-stamp order, and a burst of equal stamps is one sample (``values`` rows follow)."""
    st = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    order = np.argsort(st, kind="stable")
    st, vals = st[order], values[order]
    keep = np.concatenate([[True], np.diff(st) > 0])
    return st[keep], vals[keep]


def interpolate_planar(
    stamps_ns: I64, poses: F64, query_ns: I64, max_gap_ns: int
) -> tuple[NDArray[np.bool_], F64]:
    """Planar poses ``(N, 3)`` at ``query_ns``: ``(valid (Q,), poses (Q, 3))``, NaN where not
    valid (:func:`bracket_stamps`); linear x, y and shortest-arc yaw between the bracketing
    samples (:func:`tagloc_cli.geometry.se2_interpolate`)."""
    t = np.asarray(query_ns, dtype=np.int64)
    out = np.full((t.size, 3), np.nan)
    if np.asarray(stamps_ns).size == 0 or t.size == 0:
        return np.zeros(t.size, dtype=bool), out
    b = bracket_stamps(stamps_ns, t, max_gap_ns)
    out[b.valid] = geometry.se2_interpolate(poses[b.lo], poses[b.hi], b.frac)[b.valid]
    return b.valid, out
