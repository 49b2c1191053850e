"""nav2's ``beam`` model (``sensors/laser/beam_model.cpp``): ``p = 1 + sum pz^3`` over the used
beams, the expected ranges by exact vectorized ray casting (:mod:`tagloc_cli.mcl.raycast`).

The formulas are in :mod:`tagloc_cli.mcl.laser`'s docstring with the other nav2 models; tagloc's
tempered variant (``beam_tempered``) subclasses :class:`BeamModel` in
:mod:`tagloc_cli.mcl.laser_tempered`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import ParamError
from tagloc_cli.maps import OccupancyMap
from tagloc_cli.mcl.laser import F64, LaserObservation, PreparedScan, laser_origins, prepare_scan
from tagloc_cli.mcl.params import AmclParams
from tagloc_cli.mcl.raycast import RangeCaster, cv2_into, tile_rows

# exp() of an argument below about -512 takes libm's slow special-case path (2-4x the cost of
# the ordinary one, measured here), and cv2.exp's is ~30x slower where its results are
# subnormal (-745 to -708); exp(-500) = 7.1e-218 is already far below any pz term's half-ulp
# (see _exp_floor)
_EXP_FLOOR = -500.0


def _exp_floor(z_hit: float, const: F64) -> float | None:
    """A lower bound for the Gaussian term's exponent that changes no pz bit, or None.

    pz = (z_hit e + s) + c per beam, e = exp(q), s >= 0 the short term, c = const > 0. Raising
    q < _EXP_FLOOR to _EXP_FLOOR changes z_hit e only below E = z_hit exp(_EXP_FLOOR) (rounded
    up). If s >= 2^54 E, z_hit e + s rounds to s either way (a half-ulp of s exceeds E); if not,
    the sum is below 2^55 E, under c's half-ulp once c >= 2^110 E: the sum plus c rounds to c
    either way. So pz (and pz^3) keeps its bits when every beam's c >= 2^110 E (z_rand > 0
    gives c >= z_rand / range_max: about 1e-184 z_hit is enough); else no floor (z_rand = 0).
    """
    if const.size == 0:
        return None
    bound = 2.0**110 * z_hit * math.exp(_EXP_FLOOR) * (1.0 + 2.0**-40)
    return _EXP_FLOOR if float(const.min()) >= bound else None


def fast_exp(x: F64) -> F64:
    """``exp(x)`` in place for a C-contiguous float64 ``x``, by OpenCV: within 3 ulp of numpy's
    (libm's) exp, the same special values (0 below -745, inf above 709.8, NaN), on the calling
    thread (``cv2.exp`` does not use OpenCV's thread pool). Returns ``x``."""
    return cv2_into(cv2.exp(x, dst=x), x) if x.size else x


def cube(x: F64, out: F64) -> F64:
    """``x * x * x`` into ``out`` (float64, C-contiguous, the same size) by ``cv2.pow(x, 3)``:
    OpenCV raises to an integer power by repeated multiplication, ``x * (x * x)`` here, the same
    bits as numpy's ``(x * x) * x`` (a product of the same two operands), in one pass instead of
    two (42 against 81 us for 120k beams here), on the calling thread. Returns ``out``."""
    return cv2_into(cv2.pow(x, 3, out), out) if x.size else out


class BeamModel:
    """nav2's ``beam`` model: p = 1 + sum pz^3, expected ranges by exact vectorized ray casting.

    DEPARTURE (rounding only): the Gaussian term's float64 exp() is OpenCV's (``cv2.exp``, within
    3 ulp of libm's, about 8x faster here: numpy's float64 exp is libm's scalar loop on a CPU
    without AVX-512, ~11 ns per beam, a sixth of the update at 2 000 particles); ``exact = True``
    (class or instance) keeps numpy's exp, the reference the tests compare it with.
    """

    rule = "floor"
    exact = False

    def __init__(self, params: AmclParams, occ_map: OccupancyMap,
                 caster: RangeCaster | None = None) -> None:
        self.params = params
        self.map = occ_map
        self.caster = caster if caster is not None else RangeCaster(occ_map)

    def beams_used(self, scan: LaserObservation) -> tuple[PreparedScan, NDArray[np.int64], F64, float] | None:
        """The prepared scan, the beams the model uses, their readings and range_max; None when
        no beam is usable."""
        p = self.params
        prep = prepare_scan(scan, p, self.rule)
        rmax = prep.range_max_m
        if not math.isfinite(rmax):
            raise ParamError("the beam model casts rays to range_max, but the scan's range_max is "
                             f"{scan.range_max_m!r} and laser_max_range is "
                             f"{p.laser_max_range!r}; set laser_max_range > 0")
        if rmax <= 0:
            return None
        # DEPARTURE: nav2 lets a NaN reading turn every weight into NaN; we drop NaN beams. A +inf
        # reading gives pz = 0 in nav2 (it adds nothing), so dropping it is the same.
        beams = np.flatnonzero(np.isfinite(prep.ranges_m))
        if beams.size == 0:
            return None
        return prep, beams, prep.ranges_m[beams], rmax

    def cast(self, poses: F64, prep: PreparedScan, beams: NDArray[np.int64], obs: F64, rmax: float,
             reduce: Callable[[F64], F64]) -> F64:
        """``reduce`` of the expected ranges of ``beams`` from each pose, chunk by chunk."""
        poses = np.asarray(poses, dtype=np.float64)
        # Stop casting once the expected range exceeds the reading by the cutoff: beyond it the
        # Gaussian term is below exp(-cutoff^2 / 2) and the other terms do not depend on the
        # exact expected range, so reporting range_max there changes pz by < z_hit * 1e-14.
        limit = obs + self.params.beam_cutoff_sigmas * self.params.sigma_hit
        yaw = poses[:, 2]
        # (a laser at the base origin: the poses' x, y; the caster reads 0 for a non-finite yaw)
        origins = laser_origins(poses, prep.offset_xy)
        # the ray caster hands over the expected ranges chunk by chunk (still in cache)
        return self.caster.cast_reduce(origins, yaw, prep.bearings_rad[beams], rmax, reduce, limit)

    def log_likelihood(self, poses: F64, scan: LaserObservation) -> F64 | None:
        used = self.beams_used(scan)
        if used is None:
            return None
        prep, beams, obs, rmax = used
        return np.log1p(self.cast(poses, prep, beams, obs, rmax, self._pz_cubed_sums(obs, rmax)))

    def _beam_terms(self, obs: F64, rmax: float) -> tuple[F64, F64]:
        """Per beam: the short-reading term (used where expected > measured) and the constant
        max-range / random term."""
        p = self.params
        short = p.z_short * p.lambda_short * np.exp(-p.lambda_short * obs)
        const = (obs == rmax) * p.z_max + (obs < rmax) * (p.z_rand / rmax)
        return short, const

    def pz_cubed(self, obs: F64, expected: F64, rmax: float) -> F64:
        """pz^3 ``(N, B)`` for measured ``obs (B,)`` and expected ranges ``(N, B)``."""
        p = self.params
        z = obs[None, :] - expected
        pz = p.z_hit * np.exp(z * z * (-1.0 / (2.0 * p.sigma_hit * p.sigma_hit)))
        short, const = self._beam_terms(obs, rmax)
        pz += (z < 0.0) * short[None, :]  # arithmetic, not np.where: several times faster
        pz += const[None, :]
        return pz * pz * pz

    def _pz_pass(self, obs: F64, rmax: float, *, exp32: bool = False,
                 terms: tuple[F64, F64] | None = None) -> Callable[[F64], tuple[F64, F64, int]]:
        """``expected (rows, B) -> (pz, spare, rows)``: the beam model's pz (hit, short, max,
        random) flat in a reused buffer, and a spare buffer of the same size, computed with
        the per-beam terms tiled once and every pass in place (broadcasting against (B,) rows
        costs several times a plain elementwise pass). With ``exact``, the same operations on the
        same operands as :meth:`pz_cubed`'s broadcast form, so the same bits (without, the exp's
        last bits are OpenCV's); the callers reduce pz their way.

        ``exp32``: the Gaussian's exp() in float32 (numpy's SIMD loop), the rest in float64: a
        rounding change, for tagloc's own models only (``BeamTemperedModel``). Otherwise the
        float64 exp() is :func:`fast_exp` unless ``exact`` (class docstring). ``terms``: the
        :meth:`_beam_terms` of ``obs`` when the caller has them.
        """
        p = self.params
        b = obs.size
        short, const = self._beam_terms(obs, rmax) if terms is None else terms
        tiles: dict[str, F64] = {}
        bufs: dict[str, NDArray[Any]] = {}
        scale = -1.0 / (2.0 * p.sigma_hit * p.sigma_hit)
        # (float32's exp has no slow path to avoid: no floor there)
        floor = None if exp32 else _exp_floor(p.z_hit, const)
        exact = self.exact

        def pz(expected: F64) -> tuple[F64, F64, int]:
            rows = expected.shape[0]
            n = rows * b
            if tiles.get("obs", np.zeros(0)).size < n:
                tiles.update(obs=tile_rows(obs, rows), short=tile_rows(short, rows),
                             const=tile_rows(const, rows))
                bufs.update(z=np.empty(n), q=np.empty(n), neg=np.empty(n, dtype=bool),
                            e=np.empty(n if exp32 else 0, dtype=np.float32))
            z, q, neg = bufs["z"][:n], bufs["q"][:n], bufs["neg"][:n]
            np.subtract(tiles["obs"][:n], expected.reshape(-1), out=z)
            np.multiply(z, z, out=q)
            q *= scale
            if exp32:
                e = bufs["e"][:n]
                np.exp(q, out=e, dtype=np.float32, casting="same_kind")
                np.multiply(e, p.z_hit, out=q, dtype=np.float64)
            else:
                if floor is not None:
                    np.maximum(q, floor, out=q)
                if exact:
                    np.exp(q, out=q)
                else:
                    fast_exp(q)
                q *= p.z_hit
            np.less(z, 0.0, out=neg)
            np.multiply(neg, tiles["short"][:n], out=z)
            q += z
            q += tiles["const"][:n]
            return q, z, rows

        return pz

    def _pz_cubed_sums(self, obs: F64, rmax: float) -> Callable[[F64], F64]:
        """``expected (rows, B) -> pz_cubed(obs, expected, rmax).sum(axis=1)``, bit for bit with
        ``exact`` (:meth:`_pz_pass`)."""
        b = obs.size
        pz_pass = self._pz_pass(obs, rmax)

        def sums(expected: F64) -> F64:
            q, z, rows = pz_pass(expected)
            return cube(q, z).reshape(rows, b).sum(axis=1)

        return sums
