"""Laser models with nav2_amcl's formulas (``sensors/laser/*.cpp``), vectorized over particles and beams.

Each model returns per-particle *log*-likelihoods ``(N,)``; adding them to the log-weights and
normalizing gives exactly nav2's normalized weights (nav2 multiplies ``weight *= p`` and divides by
the total; we add ``log p`` and subtract the logsumexp). What ``p`` is:

* ``likelihood_field`` (LikelihoodFieldModel::sensorFunction): ``p = 1 + sum_beams pz^3`` with
  ``pz = z_hit exp(-d^2 / (2 sigma_hit^2)) + z_rand / range_max``, ``d`` the distance from the beam
  end's cell to the nearest occupied cell (``laser_likelihood_max_dist`` when off the map or
  farther). Max-range (``>= range_max``) and NaN beams are skipped. (nav2's "ad-hoc" sum of cubes,
  not a product; note the leading 1.)
* ``beam`` (BeamModel::sensorFunction, in :mod:`tagloc_cli.mcl.laser_beam`): ``p = 1 + sum pz^3``
  with ``pz = z_hit exp(-(r - r*)^2 / (2 sigma_hit^2)) + [r < r*] z_short lambda_short
  exp(-lambda_short r) + [r == range_max] z_max + [r < range_max] z_rand / range_max``, ``r*``
  from :mod:`tagloc_cli.mcl.raycast`.
* ``likelihood_field_prob`` (LikelihoodFieldModelProb::sensorFunction): ``log p = sum log pz``
  (the likelihood-field ``pz``), optionally with beam skipping.

tagloc's own models (not nav2's; nav2's three above keep their formulas exactly), in
:mod:`tagloc_cli.mcl.laser_tempered`:

* ``likelihood_field_tempered``: ``log p = kappa * sum log pz`` (the product of
  ``likelihood_field_prob``, tempered for the correlation between beams).
* ``beam_tempered``: ``log p = kappa * sum log pz`` with the beam model's ``pz``.

Scan preparation is nav2's (amcl_node.cpp ``updateFilter``): ``range_max`` becomes
``min(scan range_max, laser_max_range)`` if ``laser_max_range > 0``; ``range_min`` becomes
``max(scan range_min, laser_min_range)`` if ``laser_min_range > 0``; readings ``<= range_min`` are
set to ``range_max``. Beams are subsampled like each nav2 model (see ``_beam_indices``). A scan
with ``beam_motion`` is then de-skewed (:mod:`tagloc_cli.mcl.deskew`; nav2 has no de-skew).

DEPARTURE (all models): a point is in cell ``floor((x - origin) / resolution)`` (map_server's rule,
tagloc's everywhere); nav2_amcl's ``MAP_GXWX`` rounds instead, i.e. its grid is shifted by half a
cell. Weights therefore equal nav2's on the same cells, not always on the same points.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli.maps import OccupancyMap
from tagloc_cli.mcl.deskew import deskew_beams
from tagloc_cli.mcl.field_sum import _MAX_CELLS, FieldSum
from tagloc_cli.mcl.params import AmclParams

F64 = NDArray[np.float64]


@dataclass
class LaserObservation:
    """One scan, as the laser model needs it.

    ``angles_rad`` are in the laser frame (any spacing); ``laser_pose_in_base`` is the laser's
    planar pose ``[x, y, yaw]`` in the robot base frame (from TF). ``ranges_m`` may hold NaN
    (invalid) and +inf (no return). An upside-down laser is given as negated angles and yaw.
    ``beam_motion`` ``(n, 3)``, optional: for a scan measured while the robot moved, the base's
    pose at each beam's time in the base frame at the scan's stamp (:mod:`tagloc_cli.mcl.deskew`);
    None: every beam measured from the pose at the stamp (nav2). Only the rows of the beams
    :func:`prepare_scan` keeps (:func:`used_beams`) are read: the others may be NaN.
    """

    ranges_m: F64
    angles_rad: F64
    laser_pose_in_base: F64 = field(default_factory=lambda: np.zeros(3))
    range_min_m: float = 0.0
    range_max_m: float = math.inf
    beam_motion: F64 | None = None

    def __post_init__(self) -> None:
        self.ranges_m = np.asarray(self.ranges_m, dtype=np.float64).reshape(-1)
        self.angles_rad = np.asarray(self.angles_rad, dtype=np.float64).reshape(-1)
        self.laser_pose_in_base = np.asarray(self.laser_pose_in_base, dtype=np.float64).reshape(3)
        if self.ranges_m.shape != self.angles_rad.shape:
            raise ValueError(f"scan has {self.ranges_m.size} ranges but {self.angles_rad.size} angles")
        if self.beam_motion is not None:
            self.beam_motion = np.asarray(self.beam_motion, dtype=np.float64)
            if self.beam_motion.shape != (self.ranges_m.size, 3):
                raise ValueError(f"scan has {self.ranges_m.size} ranges but beam_motion of shape "
                                 f"{self.beam_motion.shape}")

    @classmethod
    def from_scan(cls, ranges_m: ArrayLike, angle_min_rad: float, angle_increment_rad: float,
                  range_min_m: float, range_max_m: float,
                  laser_pose_in_base: ArrayLike = (0.0, 0.0, 0.0)) -> LaserObservation:
        """From sensor_msgs/LaserScan fields (bearing i = angle_min + i * increment, as nav2)."""
        r = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
        angles = angle_min_rad + np.arange(r.size, dtype=np.float64) * angle_increment_rad
        return cls(r, angles, np.asarray(laser_pose_in_base, dtype=np.float64),
                   float(range_min_m), float(range_max_m))


@dataclass
class PreparedScan:
    """Subsampled beams after nav2's range rules; bearings in the base frame. A de-skewed scan
    (``LaserObservation.beam_motion``) is the virtual scan of its end points seen from
    ``offset_xy`` (:func:`tagloc_cli.mcl.deskew.deskew_beams`): the models read it unchanged."""

    ranges_m: F64  # (B,) after min/max rules; NaN kept
    bearings_rad: F64  # (B,) in the base frame
    offset_xy: F64  # laser position in the base frame
    range_max_m: float


class LaserModel(Protocol):
    def log_likelihood(self, poses: F64, scan: LaserObservation) -> F64 | None:
        """``(N,)`` log-likelihoods, or None when the scan has no usable beam (skip the update)."""
        ...


@functools.lru_cache(maxsize=32)
def _beam_indices(count: int, max_beams: int, rule: str) -> NDArray[np.int64]:
    """The kept beams' indices, read-only (PERF: kept per scan size: every scan of a log asks
    for the same ones)."""
    # likelihood_field_prob.cpp: step = ceil(range_count / max_beams);
    # likelihood_field_model.cpp / beam_model.cpp: step = (range_count - 1) / (max_beams - 1).
    # DEPARTURE: beam_model.cpp does not clamp the step to >= 1 (a scan with fewer beams than
    # max_beams would loop forever there); we clamp as the likelihood field does.
    step = 1  # no beams: an empty index (and no division by max_beams - 1)
    if count:
        step = (max(1, math.ceil(count / max_beams)) if rule == "ceil"
                else max(1, (count - 1) // (max_beams - 1)))
    idx = np.arange(0, count, step, dtype=np.int64)
    idx.flags.writeable = False
    return idx


def used_beams(count: int, params: AmclParams, rule: str = "floor") -> NDArray[np.int64]:
    """The indices of the beams :func:`prepare_scan` keeps of a scan of ``count`` beams
    (``max_beams``; ``rule``: the model's, ``LikelihoodFieldModel.rule`` and its kin)."""
    return _beam_indices(count, params.max_beams, rule)


def range_limits(range_min_m: float, range_max_m: float, params: AmclParams) -> tuple[float, float]:
    """(range_min, range_max) the laser models use: nav2's rule (laser_min_range /
    laser_max_range, when > 0, narrow the scan's own limits).

    DEPARTURE: a scan whose range_max is not above its range_min (a driver publishing 0 or NaN)
    has no maximum; it counts as +inf (then laser_max_range, nav2's default 100 m, applies)
    instead of making every reading a max-range one. The log reader keeps such scans' readings
    for the same reason."""
    range_max = float(range_max_m)
    if not range_max > float(range_min_m):
        range_max = math.inf
    if params.laser_max_range > 0.0:
        range_max = min(range_max, float(params.laser_max_range))
    range_min = float(range_min_m)
    if params.laser_min_range > 0.0:
        range_min = max(range_min, float(params.laser_min_range))
    return range_min, range_max


def prepare_scan(scan: LaserObservation, params: AmclParams, rule: str = "floor") -> PreparedScan:
    """nav2's range_min/range_max rules (:func:`range_limits`) and beam subsampling."""
    range_min, range_max = range_limits(scan.range_min_m, scan.range_max_m, params)
    idx = _beam_indices(scan.ranges_m.size, params.max_beams, rule)
    r = scan.ranges_m.take(idx)  # a new array (take copies: no .copy())
    # NaN compares False, as in nav2 (and without a warning: no errstate context, ~3 us)
    r[r <= range_min] = range_max
    if scan.beam_motion is not None:
        r, bearings = deskew_beams(r, scan.angles_rad[idx], scan.beam_motion[idx],
                                   scan.laser_pose_in_base, range_max)
    else:
        bearings = scan.angles_rad.take(idx)
        bearings += scan.laser_pose_in_base[2]
    return PreparedScan(r, bearings, scan.laser_pose_in_base[:2].copy(), range_max)


def laser_origins(poses: F64, offset_xy: F64) -> F64:
    """World positions ``(N, 2)`` of the laser for each particle (read only: may be a view).

    PERF: a laser at the base origin is at the poses' x, y: a read-only view of them, without 2
    trig and 6 other passes. The formula would add ``c 0 - s 0`` (a zero's sign may differ, lost
    at the callers' first addition), and give NaN for a non-finite yaw where this keeps x, y
    (every caller reads that yaw's beams as NaN or 0 from the yaw itself).
    """
    if offset_xy[0] == 0.0 and offset_xy[1] == 0.0:
        xy = poses[:, :2].view()
        xy.flags.writeable = False
        return xy
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    x = poses[:, 0] + c * offset_xy[0] - s * offset_xy[1]
    y = poses[:, 1] + s * offset_xy[0] + c * offset_xy[1]
    return np.stack([x, y], axis=-1)


class _FieldLookup:
    """Beam end points -> values of a per-cell field padded with one ring holding the off-map value."""

    def __init__(self, occ_map: OccupancyMap) -> None:
        self.map = occ_map
        self.rows, self.cols = occ_map.rows, occ_map.cols

    def pad(self, values: NDArray[Any], off_map: float | bool) -> NDArray[Any]:
        out = np.full((self.rows + 2, self.cols + 2), off_map, dtype=values.dtype)
        out[1:-1, 1:-1] = values
        return out.ravel()

    def flat_indices(self, poses: F64, prep: PreparedScan, beams: NDArray[np.int64]) -> NDArray[np.int64]:
        """Padded flat cell index of every (particle, beam) end point, ``(N, len(beams))``."""
        m = self.map
        g = m.world_to_grid(laser_origins(poses, prep.offset_xy))  # (N, 2) in cells
        gyaw = poses[:, 2] - m.origin[2]
        r_cells = prep.ranges_m[beams] / m.resolution_m
        b = prep.bearings_rad[beams]
        ca = r_cells * np.cos(b)
        sa = r_cells * np.sin(b)
        cy = np.cos(gyaw)[:, None]
        sy = np.sin(gyaw)[:, None]
        # +1: the padding ring; clipping to [0, size+1] sends every off-map end to the ring.
        # PERF: in place, two (N, B) temporaries instead of eight, and maximum/minimum instead of
        # np.clip's Python wrapper; the same operations on the same operands (a + b == b + a in
        # IEEE arithmetic), so the same bits as (g + 1) + (cy * ca - sy * sa) clipped.
        gx = np.multiply(cy, ca)
        tmp = np.multiply(sy, sa)
        gx -= tmp
        gx += g[:, 0:1] + 1.0
        gy = np.multiply(sy, ca)
        np.multiply(cy, sa, out=tmp)
        gy += tmp
        gy += g[:, 1:2] + 1.0
        np.maximum(gx, 0.0, out=gx)
        np.minimum(gx, self.cols + 1.0, out=gx)
        np.maximum(gy, 0.0, out=gy)
        np.minimum(gy, self.rows + 1.0, out=gy)
        ix = gx.astype(np.int64)  # truncation == floor on non-negative values
        iy = gy.astype(np.int64)
        iy *= self.cols + 2
        iy += ix
        return iy


class LikelihoodFieldModel:
    """nav2's ``likelihood_field``: p = 1 + sum pz^3 over the non-max, non-NaN beams.

    DEPARTURE (rounding only): the end points and the sum run in float32
    (:mod:`tagloc_cli.mcl.field_sum`, 3x faster), so an end point within ~1e-4 cells of a cell
    border may read the neighbouring cell (replay accuracy over 10 seeds unchanged, see the
    module). ``exact = True`` (class or instance) keeps the float64 reference path (end points
    in double as nav2, the float32 field summed in float64).
    """

    rule = "floor"
    exact = False

    def __init__(self, params: AmclParams, occ_map: OccupancyMap) -> None:
        self.params = params
        self.map = occ_map
        self.max_dist_m = float(params.laser_likelihood_max_dist)
        self._dist = occ_map.distance_field_m(self.max_dist_m)  # float32, cached by the map
        self._lookup = _FieldLookup(occ_map)
        self._cache: dict[float, NDArray[Any]] = {}
        self._field_sum = FieldSum(occ_map.rows, occ_map.cols)

    def _pz(self, d: NDArray[np.floating], range_max: float) -> NDArray[np.float64]:
        p = self.params
        d64 = np.asarray(d, dtype=np.float64)
        return p.z_hit * np.exp(-(d64 * d64) / (2.0 * p.sigma_hit * p.sigma_hit)) + p.z_rand / range_max

    def _cube_field(self, range_max: float) -> NDArray[Any]:
        # pz depends on the cell only (and on range_max through z_rand / range_max), so pz^3 is
        # computed once per cell: a beam then costs one gather. Float32 like nav2's occ_dist.
        f = self._cache.get(range_max)
        if f is None:
            pz_off = float(self._pz(np.array(self.max_dist_m), range_max))
            f = self._lookup.pad((self._pz(self._dist, range_max) ** 3).astype(np.float32),
                                 pz_off**3)
            self._cache[range_max] = f
        return f

    def usable_beams(self, prep: PreparedScan) -> NDArray[np.int64]:
        # (comparisons with NaN are False without a warning: no errstate context, ~4 us)
        ok = np.isfinite(prep.ranges_m)
        ok &= prep.ranges_m < prep.range_max_m
        return ok.nonzero()[0]

    def log_likelihood(self, poses: F64, scan: LaserObservation, *,
                       cos_sin: F64 | None = None) -> F64 | None:
        """``cos_sin``: ``(2, N)`` cos and sin of the poses' yaws when the caller has them
        (``ParticleFilter.cos_sin``; read, not modified)."""
        prep = prepare_scan(scan, self.params, self.rule)
        beams = self.usable_beams(prep)
        if beams.size == 0 or not prep.range_max_m > 0:
            return None  # (an infinite range_max is fine here: z_rand / range_max = 0, as nav2)
        poses = np.asarray(poses, dtype=np.float64)
        field_ = self._cube_field(prep.range_max_m)
        if not self.exact:
            # log1p in float64 of the float32 sums (cast exactly, in the ufunc's buffer)
            return np.log1p(self._field_sums(field_, poses, prep, beams, cos_sin), dtype=np.float64)
        total = np.empty(poses.shape[0])
        for lo, hi in _chunks(poses.shape[0], beams.size):
            idx = self._lookup.flat_indices(poses[lo:hi], prep, beams)
            total[lo:hi] = field_.take(idx).sum(axis=1, dtype=np.float64)
        return np.log1p(total)

    def _field_sums(self, table32: NDArray[np.float32], poses: F64, prep: PreparedScan,
                    beams: NDArray[np.int64], cos_sin: F64 | None = None) -> NDArray[np.float32]:
        """``sum over beams of table32[end point's cell]`` per particle, float32 (FieldSum).

        The laser's grid position is computed in float64 as :func:`laser_origins` and
        ``OccupancyMap.world_to_grid`` do (the same operations in the same order), in a few
        in-place passes over the kernel's own float32 rows. On an unrotated map the grid
        transform's ``1 dx + 0 dy`` is ``dx`` (the same bits for finite poses), so it is skipped.
        """
        m = self.map
        n = poses.shape[0]
        fs = self._field_sum
        q = fs.q_buffer(n)
        ox, oy = prep.offset_xy
        if m.unrotated:
            # PERF: x and y as one (2, N) block: x + c ox - s oy and y + s ox + c oy as
            # (x + c ox) + (-s) oy and (y + s ox) + c oy (a - b == a + (-b) and (-s) oy ==
            # -(s oy) in IEEE arithmetic: the same bits in half the calls)
            cs = cos_sin  # rows cos yaw, sin yaw (the grid frame's yaw is the world's)
            if cs is None:
                cs = np.empty((2, n))
                np.cos(poses[:, 2], out=cs[0])
                np.sin(poses[:, 2], out=cs[1])
            q[:2] = cs
            # a copy always: shifted in place below (a view of the caller's poses otherwise)
            g = poses[:, :2].T.copy()
            if ox != 0.0 or oy != 0.0:  # (the base-origin rule of laser_origins)
                t = np.multiply(cs, ox)
                g += t
                np.multiply(cs[::-1], np.array([[-oy], [oy]]), out=t)
                g += t
            m.unrotated_to_grid(g.T, out=g.T)  # in place, (N, 2) view
        else:
            g = m.world_to_grid(laser_origins(poses, prep.offset_xy)).T
            gyaw = poses[:, 2] - m.origin[2]
            q[0], q[1] = np.cos(gyaw), np.sin(gyaw)
        g += 1.0  # the padding ring
        np.maximum(g, -_MAX_CELLS, out=g)  # np.clip's two passes, without its Python wrapper
        np.minimum(g, _MAX_CELLS, out=g)
        q[2:] = g
        r, bearings = prep.ranges_m, prep.bearings_rad
        if beams.size != r.size:  # (all usable: beams is arange, nothing to gather)
            r, bearings = r.take(beams), bearings.take(beams)
        return fs.sum_q(table32, q, r / m.resolution_m, bearings)


class LikelihoodFieldProbModel(LikelihoodFieldModel):
    """nav2's ``likelihood_field_prob``: log p = sum log pz, with optional beam skipping.

    DEPARTURE (rounding only): as :class:`LikelihoodFieldModel`, the sum over beams runs in the
    float32 kernel (:mod:`tagloc_cli.mcl.field_sum`) on a float32 table of ``log pz``: an end
    point within ~1e-4 cells of a cell border may read the neighbouring cell, and the sum
    carries a relative error near 1e-6 (a few 1e-4 nats on a 60-beam sum). ``exact = True``
    keeps the float64 reference path (float64 end points, the float64 log table summed in
    float64). Beam skipping's count of near beams stays in float64 on either path. Replay
    accuracy is unchanged within noise (office, 10 seeds; intel and aces, 3 seeds each).

    Beam skipping (only when ``do_beamskip`` and the particle set has converged, as nav2): a beam
    is used only if more than ``beam_skip_threshold`` of the particles see its end point within
    ``beam_skip_distance`` of an obstacle; if ``beam_skip_error_threshold`` or more of the beams
    would be skipped, all are used.
    DEPARTURE: nav2 counts skipped beams over ``max_beams`` slots, including max-range / NaN beams
    (and then integrates stale values for them when it falls back to all beams); we count and
    integrate only the usable beams.
    """

    rule = "ceil"

    def __init__(self, params: AmclParams, occ_map: OccupancyMap) -> None:
        super().__init__(params, occ_map)
        self._log_cache: dict[float, NDArray[Any]] = {}
        self._log_cache32: dict[float, NDArray[np.float32]] = {}
        near = self._dist < params.beam_skip_distance
        # off the map never counts as "near" (nav2 only counts cells on the map)
        self._near = self._lookup.pad(near, False)
        self.last_beam_mask: NDArray[np.bool_] = np.zeros(0, dtype=bool)

    def _log_field(self, range_max: float) -> NDArray[Any]:
        f = self._log_cache.get(range_max)
        if f is None:
            pz_off = float(self._pz(np.array(self.max_dist_m), range_max))
            f = self._lookup.pad(np.log(self._pz(self._dist, range_max)), math.log(pz_off))
            self._log_cache[range_max] = f
        return f

    def _log_field32(self, range_max: float) -> NDArray[np.float32]:
        f = self._log_cache32.get(range_max)
        if f is None:
            f = self._log_cache32[range_max] = self._log_field(range_max).astype(np.float32)
        return f

    def log_likelihood(self, poses: F64, scan: LaserObservation,
                       converged: bool | None = None, *, cos_sin: F64 | None = None
                       ) -> F64 | None:
        """``converged``: the filter's flag (nav2 uses the set's); None computes it from poses.
        ``cos_sin``: as :meth:`LikelihoodFieldModel.log_likelihood`."""
        prep = prepare_scan(scan, self.params, self.rule)
        beams = self.usable_beams(prep)
        if beams.size == 0 or not prep.range_max_m > 0:
            return None
        poses = np.asarray(poses, dtype=np.float64)
        n = poses.shape[0]
        use = np.ones(beams.size, dtype=bool)
        if self.params.do_beamskip:
            if converged is None:
                converged = set_converged(poses, self.params.converged_dist_m)
            if converged:
                # first pass: how many particles see each beam end near an obstacle
                near_count = np.zeros(beams.size, dtype=np.int64)
                for lo, hi in _chunks(n, beams.size):
                    idx = self._lookup.flat_indices(poses[lo:hi], prep, beams)
                    near_count += self._near.take(idx).sum(axis=0)
                use = beam_skip_mask(near_count, n, self.params)
        self.last_beam_mask = use
        kept = beams[use]
        if kept.size and not self.exact:
            sums = self._field_sums(self._log_field32(prep.range_max_m), poses, prep, kept,
                                    cos_sin)
            return sums.astype(np.float64)
        field_ = self._log_field(prep.range_max_m)
        total = np.zeros(n)
        if kept.size:
            for lo, hi in _chunks(n, kept.size):
                idx = self._lookup.flat_indices(poses[lo:hi], prep, kept)
                total[lo:hi] = field_.take(idx).sum(axis=1)
        return total


def _chunks(n_particles: int, n_beams: int, rays: int = 16384) -> list[tuple[int, int]]:
    """Particle ranges of about ``rays`` rays: the (N, B) temporaries stay small and in cache
    (whole-set temporaries of 10^5 x 60 doubles made the update 5x slower per particle)."""
    step = max(1, rays // max(1, n_beams))
    return [(lo, min(n_particles, lo + step)) for lo in range(0, n_particles, step)]


def beam_skip_mask(near_count: NDArray[Any], n_particles: int, params: AmclParams
                   ) -> NDArray[np.bool_]:
    """Which beams to integrate, from how many of ``n_particles`` see each end near an obstacle."""
    frac = np.asarray(near_count, dtype=np.float64) / float(n_particles)
    use = frac > params.beam_skip_threshold
    skipped = int(np.count_nonzero(~use))
    if skipped >= use.size * params.beam_skip_error_threshold:
        # nav2: probably converged to a wrong pose; integrate every beam
        return np.ones_like(use)
    return use


def set_converged(poses: F64, dist_m: float) -> bool:
    """pf.c ``pf_update_converged``: every particle within dist of the plain mean in x and y."""
    n = poses.shape[0]
    if n == 0:
        return False
    # PERF: per column, |x - mean| <= d for all x <=> max - mean <= d and mean - min <= d (the
    # rounded difference is monotonic in x; NaN fails both). The mean is summed in row order,
    # as poses[:, :2].mean(axis=0) sums (same bits); axis-0 reductions of (N, 2) are 10x slower.
    for col in (poses[:, 0], poses[:, 1]):
        mean = col.cumsum()[-1] / n
        if not (col.max() - mean <= dist_m and mean - col.min() <= dist_m):
            return False
    return True

