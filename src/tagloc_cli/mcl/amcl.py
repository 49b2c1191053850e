"""nav2's AMCL update loop (amcl_node.cpp ``laserReceived``) around the filter core.

:class:`Amcl` bundles parameters, map, motion and laser models and a :class:`ParticleFilter`.
Replay calls :meth:`Amcl.step` per scan; a fusion layer can instead call the pieces in order
(``begin_update`` -> ``predict`` -> ``correct_laser`` / ``correct`` -> ``finish_update``), which
is what ``step`` does, so extra likelihoods (tags) and injections fit between weighting and
resampling (the paper's Algorithm 1).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli.maps import OccupancyMap
from tagloc_cli.mcl.filter import F64, Estimate, ParticleFilter
from tagloc_cli.mcl.laser import LaserObservation, LikelihoodFieldModel, LikelihoodFieldProbModel
from tagloc_cli.mcl.laser_models import make_laser_model
from tagloc_cli.mcl.motion import angle_diff, make_motion_model
from tagloc_cli.mcl.params import AmclParams


class UpdateGate:
    """nav2's ``shouldUpdateFilter``: update when |dx| > d or |dy| > d or |dyaw| > a.

    dx, dy are odom-frame differences to the odometry pose of the last filter update (not a
    distance travelled); comparisons are strict, as nav2.
    """

    def __init__(self, update_min_d: float, update_min_a: float) -> None:
        self.update_min_d = float(update_min_d)
        self.update_min_a = float(update_min_a)

    def should_update(self, odom_last_update: ArrayLike, odom_now: ArrayLike) -> bool:
        a = np.asarray(odom_last_update, dtype=np.float64).reshape(3)
        b = np.asarray(odom_now, dtype=np.float64).reshape(3)
        return bool(abs(b[0] - a[0]) > self.update_min_d or abs(b[1] - a[1]) > self.update_min_d
                    or abs(angle_diff(b[2], a[2])) > self.update_min_a)

    def opens(self, last: tuple[float, float, float], now: tuple[float, float, float]) -> bool:
        """:meth:`should_update` on Python floats (a few times cheaper), for a caller that only
        foresees updates (fusion.ahead): ``angle_diff`` with math's sin / cos, which may differ
        from numpy's in the last bit, so a yaw step within an ulp of update_min_a may differ."""
        d = now[2] - last[2]
        return (abs(now[0] - last[0]) > self.update_min_d or abs(now[1] - last[1]) > self.update_min_d
                or abs(math.atan2(math.sin(d), math.cos(d))) > self.update_min_a)


def make_free_space_sampler(occ_map: OccupancyMap) -> Callable[[int, np.random.Generator], F64]:
    """Uniform poses over the map's free cells (nav2's NEW_UNIFORM_SAMPLING: a free cell's centre,
    yaw uniform in [-pi, pi)). PERF: the free cells' centres are the map's (computed on the first
    draw from any sampler of that map object, kept with it), which a run from a known pose without
    recovery never asks for; they are a pure function of the map, so the draws are the same."""

    def sample(n: int, rng: np.random.Generator) -> F64:
        cells = occ_map.free_cells_world()  # read-only; cells[pick] copies
        if cells.shape[0] == 0:
            raise ValueError("the map has no free cell to sample from")
        pick = rng.integers(0, cells.shape[0], size=n)
        yaw = rng.random(n) * (2.0 * math.pi) - math.pi
        return np.column_stack([cells[pick], yaw])

    return sample


@dataclass
class UpdateInfo:
    """What the last :meth:`Amcl.step` did."""

    updated: bool = False  # the gate opened (or the first scan / a forced update)
    laser_used: bool = False  # the scan had usable beams and weighted the particles
    resampled: bool = False
    n_random: int = 0  # recovery particles drawn at the resampling


class Amcl:
    """The AMCL loop of nav2 on a fixed map. Odometry poses are in the odom frame."""

    def __init__(self, params: AmclParams, occupancy_map: OccupancyMap,
                 rng: np.random.Generator) -> None:
        self.params = params.validate()
        self.map = occupancy_map
        self.rng = rng
        self.motion = make_motion_model(params.motion_model, params.alpha1, params.alpha2,
                                        params.alpha3, params.alpha4, params.alpha5)
        self.laser = make_laser_model(params, occupancy_map)
        sampler = make_free_space_sampler(occupancy_map) if occupancy_map.free.any() else None
        self.filter = ParticleFilter(params, rng, sampler)
        self.gate = UpdateGate(params.update_min_d, params.update_min_a)
        self.odom_at_update: F64 | None = None  # nav2's pf_odom_pose_; None until the first scan
        self.resample_count = 0
        self.last_info = UpdateInfo()
        self._pending_first = True

    # ------------------------------------------------------------------ initialisation

    def initialize_gaussian(self, mean: ArrayLike, cov: ArrayLike | None = None) -> None:
        """nav2 pf_init; cov defaults to diag(initial_cov_xx, initial_cov_yy, initial_cov_aa)."""
        p = self.params
        if cov is None:
            cov = np.diag([p.initial_cov_xx, p.initial_cov_yy, p.initial_cov_aa])
        self.filter.init_gaussian(mean, cov)
        self._restart()

    def initialize_from_params(self) -> None:
        """nav2 at start-up: a Gaussian at ``initial_pose`` (0, 0, 0 unless set) with the
        initial covariance (initParticleFilter / set_initial_pose)."""
        self.initialize_gaussian(np.asarray(self.params.initial_pose, dtype=np.float64))

    def initialize_global(self) -> None:
        """nav2's global localisation service: uniform over free space."""
        self.filter.init_uniform()
        self._restart()

    def _restart(self) -> None:
        # nav2 sets pf_init_ = false: the next scan only records the odometry pose and runs a
        # sensor update + resample without motion.
        self.odom_at_update = None
        self._pending_first = True

    # ------------------------------------------------------------------ pieces

    def begin_update(self, odom_pose: ArrayLike, force: bool = False) -> bool:
        """Should this scan update the filter? (first scan after init, gate open, or forced)."""
        if self.odom_at_update is None or self._pending_first:
            return True
        return force or self.gate.should_update(self.odom_at_update, odom_pose)

    def predict(self, odom_pose: ArrayLike) -> None:
        """Motion update from the odometry pose at the last update (no-op on the first scan)."""
        now = np.asarray(odom_pose, dtype=np.float64).reshape(3)
        if self.odom_at_update is not None and not self._pending_first:
            self.filter.predict(self.motion, self.odom_at_update, now)

    def correct_laser(self, scan: LaserObservation | None) -> bool:
        """Weight by the laser model; False (nothing changed) for a missing / all-invalid scan."""
        ll = self.laser_log_likelihood(scan)
        if ll is None:
            return False
        return self.filter.update(ll)

    def laser_log_likelihood(self, scan: LaserObservation | None) -> F64 | None:
        """The laser model's log-likelihoods of the particles (None: nothing to weight)."""
        if scan is None:
            return None
        poses = self.filter.poses
        if isinstance(self.laser, LikelihoodFieldProbModel):
            # (the flag is tested when read: only beam skipping needs it)
            converged = self.filter.converged if self.params.do_beamskip else False
            return self.laser.log_likelihood(poses, scan, converged=converged,
                                             cos_sin=self.filter.cos_sin())
        if isinstance(self.laser, LikelihoodFieldModel):
            # the filter's cos / sin of the yaws: computed once, shared with the estimate
            return self.laser.log_likelihood(poses, scan, cos_sin=self.filter.cos_sin())
        return self.laser.log_likelihood(poses, scan)

    def correct(self, log_likelihoods: ArrayLike) -> bool:
        """Weight by any other sensor (e.g. a tag model): log-likelihoods (N,)."""
        return self.filter.update(log_likelihoods)

    def finish_update(self, odom_pose: ArrayLike, weighted: bool) -> bool:
        """Record the odometry pose and resample every resample_interval weighted updates."""
        self.odom_at_update = np.asarray(odom_pose, dtype=np.float64).reshape(3).copy()
        self._pending_first = False
        if not weighted:
            return False
        self.resample_count += 1
        if self.resample_count % self.params.resample_interval:
            return False
        return self.filter.resample()

    def estimate(self) -> Estimate:
        return self.filter.estimate()

    # ------------------------------------------------------------------ convenience

    def step(self, odom_pose: ArrayLike, scan: LaserObservation | None, force: bool = False,
             extra_log_likelihood: Callable[[F64], NDArray[np.float64] | None] | None = None,
             before_resample: Callable[[Amcl], None] | None = None) -> Estimate | None:
        """One scan through nav2's loop; None when the gate keeps the filter as it is.

        ``extra_log_likelihood(poses) -> (N,) | None`` is added after the laser (tags);
        ``before_resample(self)`` runs after weighting, before resampling (injections).
        DEPARTURE: a scan without usable beams (None, all NaN) still applies the motion but
        neither weights nor resamples (nav2 would weight by 1 and resample anyway).
        """
        info = UpdateInfo()
        self.last_info = info
        if not self.begin_update(odom_pose, force):
            return None
        info.updated = True
        if self._pending_first:
            self.resample_count = 0
        self.predict(odom_pose)
        weighted = self.correct_laser(scan)
        info.laser_used = weighted
        if extra_log_likelihood is not None:
            ll = extra_log_likelihood(self.filter.poses)
            if ll is not None:
                weighted = self.correct(ll) or weighted
        if before_resample is not None:
            before_resample(self)
        info.resampled = self.finish_update(odom_pose, weighted)
        info.n_random = self.filter.last_n_random if info.resampled else 0
        return self.estimate()
