"""What the laser tells about the pose along a route, and how far odometry drifts without it.

**Information.** At each route pose a scan is rendered on the map with the laser's geometry
(exact ray casting, ``sim/raycast.py``: the same walls the simulator's laser sees). The
likelihood-field model scores a beam by the distance of its endpoint ``e`` to the nearest wall;
at a wall, that distance's gradient is the wall's normal ``n``, and the endpoint moves rigidly
with the robot, so a pose change ``(dx, dy, dyaw)`` moves it by ``n . (dx, dy) + dyaw *
n . perp(e - p)``. With Gaussian endpoint noise ``sigma`` each returning beam adds
``J^T J / sigma^2`` (``J = [n_x, n_y, n . perp(e - p)]``) to the Fisher information; beams
without a return add nothing (as in nav2, max-range readings are skipped). The position
block, with yaw marginalised out (Schur complement), has a weakest direction (its smallest
eigenvalue): along a corridor whose ends are out of range that eigenvalue is zero.

**Drift.** A 2-D Kalman-style accumulation along the route (a documented model, not a filter
run). Where the laser says nothing about a direction, AMCL's estimate random-walks along it
with the filter's *own* motion noise: each update (one per ``update_min_d_m`` travelled)
spreads the particles by nav2's ``alpha3 * d^2`` translation variance and the flat likelihood
cannot pull them back. So the process noise is isotropic ``alpha3 * update_min_d_m`` m^2 per
metre (nav2's defaults: 0.05 m^2/m; on corridor_low the laser-only error reaches 0.24 m within
the first 3 m, as this predicts), plus the odometry's systematic error, ``scale_error`` times
the displacement (wheel radius error: it adds up coherently, so it is tracked as a vector ``g``
with error ``eps * g``, ``eps ~ N(0, scale_error^2)``). Each step the laser's information (one
scan per ``update_min_d_m``) and any tag fixes correct both parts by the same gain:
``P+ = (I + P I)^-1 P``, ``g+ = (I + P I)^-1 g``. The predicted position error covariance is
``P + scale_error^2 g g^T``; its largest standard deviation is the *drift* a stretch is judged
by, and its standard deviation along the laser's weakest direction is reported per pose.
DEPARTURE from a textbook EKF: the laser's information is one rendered scan's Fisher
information with independent beams (nav2's own assumption), not the filter's particle spread.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.maps import OccupancyMap
from tagloc_cli.planning.sensors import LaserGeometry
from tagloc_cli.sim.raycast import GridRaycaster

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class DriftModel:
    alpha3: float = 0.2  # the filter's translation noise from translation (nav2's default)
    scale_error: float = 0.01  # odometry's systematic distance error
    update_min_d_m: float = 0.25  # nav2's default: the filter sees one scan per 0.25 m
    initial_std_m: float = 0.05

    @property
    def noise_m2_per_m(self) -> float:
        """Variance the filter's motion noise adds per metre: alpha3 d^2 per update of d."""
        return self.alpha3 * self.update_min_d_m


def scan_information(occ: OccupancyMap, poses: F64, laser: LaserGeometry,
                     caster: GridRaycaster | None = None) -> F64:
    """Fisher information ``(N, 3, 3)`` of one scan about (x, y, yaw) at each pose."""
    rc = caster if caster is not None else GridRaycaster(occ)
    beams = laser.angles_rad()
    c0, s0 = np.cos(occ.origin[2]), np.sin(occ.origin[2])
    out = np.zeros((len(poses), 3, 3))
    w = 1.0 / laser.sigma_m ** 2
    for k, (x, y, yaw) in enumerate(poses):
        c, s = np.cos(yaw), np.sin(yaw)
        ox = x + c * laser.mount_x_m - s * laser.mount_y_m
        oy = y + s * laser.mount_x_m + c * laser.mount_y_m
        ang = yaw + laser.mount_yaw_rad + beams
        r, kind = rc.cast((ox, oy), ang, laser.range_max_m)
        hit = np.isfinite(r)
        if not hit.any():
            continue
        r, kind, ang = r[hit], kind[hit], ang[hit]
        dx, dy = np.cos(ang), np.sin(ang)
        # The face's normal in the grid frame looks back at the laser (against the ray).
        g_dx = c0 * dx + s0 * dy
        g_dy = -s0 * dx + c0 * dy
        nx_g = np.where(kind == 0, -np.sign(g_dx), 0.0)
        ny_g = np.where(kind == 1, -np.sign(g_dy), 0.0)
        nx = c0 * nx_g - s0 * ny_g
        ny = s0 * nx_g + c0 * ny_g
        ex, ey = ox + r * dx - x, oy + r * dy - y  # endpoint relative to the robot
        # n . perp(e - p) with perp(v) = (-v_y, v_x)
        nyaw = -nx * ey + ny * ex
        J = np.stack([nx, ny, nyaw], axis=-1)
        out[k] = w * (J.T @ J)
    return out


def position_information(fisher: F64) -> F64:
    """The (x, y) block with yaw marginalised out: ``I_pp - I_py I_yy^-1 I_yp`` ``(N, 2, 2)``."""
    ipp = fisher[:, :2, :2]
    ipy = fisher[:, :2, 2]
    iyy = fisher[:, 2, 2]
    safe = np.where(iyy > 1e-12, iyy, 1.0)
    corr = np.where((iyy > 1e-12)[:, None, None], ipy[:, :, None] * ipy[:, None, :] / safe[:, None, None], 0.0)
    out = ipp - corr
    return 0.5 * (out + np.transpose(out, (0, 2, 1)))


def weakest(info_pos: F64) -> tuple[F64, F64]:
    """Smallest eigenvalue ``(N,)`` of each 2x2 information and its direction (yaw, rad)."""
    vals, vecs = np.linalg.eigh(info_pos)
    lam = np.maximum(vals[:, 0], 0.0)
    v = vecs[:, :, 0]
    direction = np.arctan2(v[:, 1], v[:, 0])
    # A direction is a line: fold it into (-pi/2, pi/2].
    direction = np.where(direction > np.pi / 2, direction - np.pi, direction)
    direction = np.where(direction <= -np.pi / 2, direction + np.pi, direction)
    return lam, direction


def _inv_i_plus(P: F64, info: F64) -> F64:
    """``(I + P @ info)^-1`` for stacks of 2x2 matrices (closed form)."""
    a = 1.0 + P[..., 0, 0] * info[..., 0, 0] + P[..., 0, 1] * info[..., 1, 0]
    b = P[..., 0, 0] * info[..., 0, 1] + P[..., 0, 1] * info[..., 1, 1]
    c = P[..., 1, 0] * info[..., 0, 0] + P[..., 1, 1] * info[..., 1, 0]
    d = 1.0 + P[..., 1, 0] * info[..., 0, 1] + P[..., 1, 1] * info[..., 1, 1]
    det = a * d - b * c
    out = np.empty(P.shape)
    out[..., 0, 0] = d / det
    out[..., 0, 1] = -b / det
    out[..., 1, 0] = -c / det
    out[..., 1, 1] = a / det
    return out


def predict_drift(xy: F64, laser_info: F64, model: DriftModel, extra_info: F64 | None = None,
                  directions: F64 | None = None) -> tuple[F64, F64]:
    """Predicted drift along the route: the worst-direction std ``(..., N)`` and the std along
    ``directions`` (yaw per pose, e.g. the laser's weakest) ``(..., N)``.

    ``laser_info`` is one scan's position information per pose ``(N, 2, 2)``; ``extra_info``
    (``(..., N)``: isotropic information per step, e.g. tag fixes, one row per candidate
    layout) is added per step as it is. Vectorized over the leading axes of ``extra_info``.
    """
    n = len(xy)
    step = np.concatenate([[0.0], np.hypot(*np.diff(xy, axis=0).T)])
    scans = np.minimum(step / model.update_min_d_m, 1.0)
    scans[0] = 1.0
    lead: tuple[int, ...] = () if extra_info is None else extra_info.shape[:-1]
    eye = np.eye(2)
    P = np.zeros((*lead, 2, 2))
    P[..., 0, 0] = P[..., 1, 1] = model.initial_std_m ** 2
    g = np.zeros((*lead, 2))
    worst = np.empty((*lead, n))
    along = np.empty((*lead, n))
    u = None if directions is None else np.stack([np.cos(directions), np.sin(directions)], -1)
    eps2 = model.scale_error ** 2
    for k in range(n):
        if k:
            q = model.noise_m2_per_m * step[k]
            P[..., 0, 0] += q
            P[..., 1, 1] += q
            g = g + (xy[k] - xy[k - 1])
        info = laser_info[k] * scans[k]
        if extra_info is not None:
            info = info + extra_info[..., k, None, None] * eye
        m = _inv_i_plus(P, np.broadcast_to(info, P.shape))
        P = m @ P
        P = 0.5 * (P + np.swapaxes(P, -1, -2))
        g = np.einsum("...ij,...j->...i", m, g)
        C = P + eps2 * g[..., :, None] * g[..., None, :]
        tr = C[..., 0, 0] + C[..., 1, 1]
        det = C[..., 0, 0] * C[..., 1, 1] - C[..., 0, 1] ** 2
        lam_max = 0.5 * tr + np.sqrt(np.maximum(0.25 * tr * tr - det, 0.0))
        worst[..., k] = np.sqrt(lam_max)
        if u is not None:
            uk = u[k]
            along[..., k] = np.sqrt(np.maximum(
                C[..., 0, 0] * uk[0] ** 2 + 2 * C[..., 0, 1] * uk[0] * uk[1] + C[..., 1, 1] * uk[1] ** 2,
                0.0))
        else:
            along[..., k] = worst[..., k]
    return worst, along


__all__ = ["DriftModel", "position_information", "predict_drift", "scan_information", "weakest"]
