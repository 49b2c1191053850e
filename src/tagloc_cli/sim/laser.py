"""2-D laser scanner: exact ray casting on the map grid, Gaussian noise, dropouts, spurious
max-range readings.

All beams of a scan are taken at one pose (the header stamp): a 10 Hz scanner at 0.5 m/s moves
5 cm during a sweep, which real drivers also leave uncorrected.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.sim.config import LaserConfig
from tagloc_cli.sim.raycast import GridRaycaster

F64 = NDArray[np.float64]


def beam_angles(cfg: LaserConfig) -> tuple[float, float, int]:
    """(angle_min, angle_increment, count) in the laser frame, centred on its +x axis.

    A 360 degree scan has fov/step beams (the last beam is not the first one again); a partial
    fov has fov/step + 1 beams covering both ends.
    """
    inc = np.deg2rad(cfg.step_deg)
    full = abs(cfg.fov_deg - 360.0) < 1e-9
    n_steps = round(cfg.fov_deg / cfg.step_deg)
    n = n_steps if full else n_steps + 1
    angle_min = -np.pi if full else -0.5 * (n - 1) * inc
    return float(angle_min), float(inc), n


class LaserSim:
    def __init__(self, cfg: LaserConfig, raycaster: GridRaycaster) -> None:
        self.cfg = cfg
        self.raycaster = raycaster
        self.angle_min, self.angle_inc, self.n_beams = beam_angles(cfg)
        self.angles = self.angle_min + self.angle_inc * np.arange(self.n_beams)
        # The true mount (the TF written to the log says mount_yaw_deg alone).
        self.mount = np.array([cfg.mount_x_m, cfg.mount_y_m,
                               np.deg2rad(cfg.mount_yaw_deg + cfg.mount_yaw_error_deg)])

    def true_ranges(self, base_pose: F64) -> F64:
        """Noise-free ranges (inf where nothing is within range_max) from a base_link pose."""
        lp = geo.se2_compose(np.asarray(base_pose, float), self.mount)
        d, _ = self.raycaster.cast(lp[:2], lp[2] + self.angles, self.cfg.range_max_m)
        return d

    def scan(self, base_pose: F64, rng: np.random.Generator,
             degrade_rng: np.random.Generator | None = None) -> NDArray[np.float32]:
        """One scan as written to the log (float32, no-return beams encoded per config).

        ``degrade_rng`` draws the spurious max-range readings (``max_range_prob``); a stream of
        its own, so that the noise and dropouts are the same with or without them."""
        cfg = self.cfg
        d = self.true_ranges(base_pose)
        # Always draw the same amount per scan, so streams stay aligned across settings.
        noise = rng.standard_normal(self.n_beams) * cfg.noise_std_m
        dropped = rng.random(self.n_beams) < cfg.dropout_prob
        r = d + noise
        no_return = ~np.isfinite(d) | dropped | (r > cfg.range_max_m)
        r = np.maximum(r, cfg.range_min_m)
        r[no_return] = np.inf if cfg.no_return == "inf" else cfg.range_max_m
        if cfg.max_range_prob > 0:
            if degrade_rng is None:
                raise ValueError("laser.max_range_prob > 0 needs a degrade_rng")
            r[degrade_rng.random(self.n_beams) < cfg.max_range_prob] = cfg.range_max_m
        return r.astype(np.float32)
