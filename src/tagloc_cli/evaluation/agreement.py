"""Map agreement: how well a run's scans land on the map's walls at the run's poses (pure numpy).

For each filter update the scan the filter weighed is placed at the run's estimate; its valid end
points (finite, above range_min and short of range_max: the readings the laser models use, with
replay's range rules) are looked up in the map's exact distance field (:meth:`OccupancyMap.
distance_field_m`, computed once). Per update:

- ``agreement``: the share of valid end points within ``agreement_dist_m`` of an occupied cell
  centre (a point off the map counts as far);
- ``mean_dist_m``: their mean distance to the nearest obstacle, each capped at ``cap_m`` (a few
  end points on unmapped furniture must not dominate);
- ``n_valid``: how many end points there were (0: agreement NaN).

Ground truth is not needed: a localized robot's walls are where the map has them, a lost one's are
not. It cannot tell apart two places that look alike (a symmetric building): there the scan fits
at the wrong pose too, and only the cloud's spread or tag fixes can say something.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry
from tagloc_cli.maps import OccupancyMap

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: Distance (m) each end point's distance is capped at in the mean (and the field's cap).
DIST_CAP_M = 1.0
#: Updates placed per batch: bounds the memory of a 1440-beam scan log to a few hundred MB.
_CHUNK = 2048


@dataclass(frozen=True)
class ScanBatch:
    """Scans of equal beam count, one row per update: ``ranges_m`` / ``angles_rad`` (K, B) in the
    robot's base frame sense (an upside-down laser's angles already negated), the laser's planar
    pose in base (K, 3) and the usable range limits (K,)."""

    ranges_m: F64
    angles_rad: F64
    laser_in_base: F64
    range_min_m: F64
    range_max_m: F64


@dataclass(frozen=True)
class Agreement:
    """Per update (K,): share of end points near a wall, their mean capped distance, their count."""

    agreement: F64
    mean_dist_m: F64
    n_valid: I64


def end_points(poses: F64, batch: ScanBatch) -> tuple[F64, NDArray[np.bool_]]:
    """World end points (K, B, 2) of the scans placed at ``poses`` (K, 3), and which are valid."""
    laser = geometry.se2_compose(poses, batch.laser_in_base)  # (K, 3)
    r = batch.ranges_m
    with np.errstate(invalid="ignore"):
        valid = (np.isfinite(r) & (r > batch.range_min_m[:, None])
                 & (r < batch.range_max_m[:, None]))
    rr = np.where(valid, r, 0.0)
    a = laser[:, 2:3] + batch.angles_rad
    pts = np.stack([laser[:, 0:1] + rr * np.cos(a), laser[:, 1:2] + rr * np.sin(a)], axis=-1)
    return pts, valid


def scan_agreement(occ: OccupancyMap, poses: F64, batch: ScanBatch, *,
                   agreement_dist_m: float = 0.10, cap_m: float = DIST_CAP_M) -> Agreement:
    """Map agreement of each scan of ``batch`` at ``poses`` (see the module docstring)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    k = poses.shape[0]
    agree = np.full(k, np.nan)
    mean = np.full(k, np.nan)
    n_valid = np.zeros(k, dtype=np.int64)
    cap = max(float(cap_m), float(agreement_dist_m))
    for s in range(0, k, _CHUNK):
        sl = slice(s, min(k, s + _CHUNK))
        part = ScanBatch(batch.ranges_m[sl], batch.angles_rad[sl], batch.laser_in_base[sl],
                         batch.range_min_m[sl], batch.range_max_m[sl])
        pts, valid = end_points(poses[sl], part)
        d = occ.distance_at(pts, cap).astype(np.float64)
        n = valid.sum(axis=1)
        near = (valid & (d <= agreement_dist_m)).sum(axis=1)
        total = np.where(valid, d, 0.0).sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            agree[sl] = np.where(n > 0, near / np.maximum(n, 1), np.nan)
            mean[sl] = np.where(n > 0, total / np.maximum(n, 1), np.nan)
        n_valid[sl] = n
    return Agreement(agree, mean, n_valid)


def perturb_poses(poses: F64, offset_m: float, yaw_rad: float, rng: np.random.Generator) -> F64:
    """``poses`` moved by ``offset_m`` in a random direction and turned by ``±yaw_rad`` (random
    sign): the perturbed run of the validation (a filter off by that much)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    k = poses.shape[0]
    theta = rng.uniform(-np.pi, np.pi, k)
    sign = rng.choice(np.array([-1.0, 1.0]), k)
    out = poses.copy()
    out[:, 0] += offset_m * np.cos(theta)
    out[:, 1] += offset_m * np.sin(theta)
    out[:, 2] = geometry.wrap_angle(out[:, 2] + sign * yaw_rad)
    return out


def summary(values: F64, below: float | None = None, weights: F64 | None = None) -> dict[str, float]:
    """mean, median, p10 and min of the finite values; with ``below``, the share of time (weights:
    each update's duration) under it."""
    v = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(v)
    out: dict[str, float] = {"n": float(ok.sum())}
    if not ok.any():
        out.update(mean=np.nan, median=np.nan, p10=np.nan, min=np.nan)
        if below is not None:
            out["share_below"] = np.nan
        return out
    x = v[ok]
    out.update(mean=float(x.mean()), median=float(np.median(x)), p10=float(np.percentile(x, 10)),
               min=float(x.min()))
    if below is not None:
        w = np.ones_like(x) if weights is None else np.asarray(weights, dtype=np.float64)[ok]
        out["share_below"] = float(w[x < below].sum() / w.sum()) if w.sum() > 0 else np.nan
    return out


def update_durations_s(stamps_ns: I64) -> F64:
    """Each update's share of time: until the next update (the last one: the median step)."""
    t = np.asarray(stamps_ns, dtype=np.int64)
    if t.size == 0:
        return np.zeros(0)
    d = np.diff(t).astype(np.float64) / 1e9
    last = float(np.median(d)) if d.size else 0.0
    return np.append(d, last)
