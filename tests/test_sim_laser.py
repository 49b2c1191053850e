"""Simulated laser scans against a slow, obviously-correct ray march on the grid."""

from __future__ import annotations

import numpy as np
import pytest

from tagloc_cli import geometry as geo
from tagloc_cli.maps import OCCUPIED, UNKNOWN, OccupancyMap
from tagloc_cli.sim.config import LaserConfig
from tagloc_cli.sim.laser import LaserSim, beam_angles
from tagloc_cli.sim.raycast import GridRaycaster
from tagloc_cli.sim.worlds import get_world


def brute_force_range(m: OccupancyMap, origin: np.ndarray, angle: float, max_range: float,
                      step: float = 0.0005) -> float:
    """March along the ray in tiny steps; the first point inside an obstacle cell."""
    d = np.arange(0.0, max_range + step, step)
    pts = origin[None, :] + d[:, None] * np.array([np.cos(angle), np.sin(angle)])[None, :]
    cells = m.world_to_cell(pts)
    inside = m.in_bounds(cells)
    hit = np.zeros(d.size, dtype=bool)
    hit[inside] = m.grid[cells[inside, 1], cells[inside, 0]] == OCCUPIED
    idx = np.flatnonzero(hit)
    return float(d[idx[0]]) if idx.size else np.inf


def random_map(rng: np.random.Generator, yaw: float = 0.0) -> OccupancyMap:
    rows, cols = 80, 100
    grid = np.zeros((rows, cols), np.int8)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = OCCUPIED
    for _ in range(25):
        r, c = rng.integers(2, rows - 6), rng.integers(2, cols - 6)
        h, w = rng.integers(1, 5, size=2)
        grid[r:r + h, c:c + w] = OCCUPIED
    grid[40:42, 10:14] = UNKNOWN  # unknown cells do not stop a beam
    grid[10:14, 10:14] = 0
    return OccupancyMap(grid=grid, resolution_m=0.05, origin=np.array([-1.3, 2.1, yaw]))


@pytest.mark.parametrize("yaw", [0.0, 0.4])
def test_cast_equals_brute_force_march(yaw: float) -> None:
    rng = np.random.default_rng(7)
    m = random_map(rng, yaw)
    rc = GridRaycaster(m)
    free = m.free_cells_world()
    compared = 0
    for k in range(6):
        origin = free[rng.integers(len(free))] + rng.uniform(-0.02, 0.02, 2)
        angles = rng.uniform(-np.pi, np.pi, 40)
        if k == 0:  # axis-parallel and diagonal rays, the corner cases of a grid
            angles = np.concatenate([angles, yaw + np.arange(8) * np.pi / 4])
        fast, kind = rc.cast(origin, angles, 3.0)
        for a, f, kd in zip(angles, fast, kind, strict=True):
            slow = brute_force_range(m, origin, a, 3.0)
            if np.isinf(slow):
                assert np.isinf(f) or f > 3.0 - 0.05
                assert np.isinf(f) == (kd == -1)
            else:
                # Exact up to the march's step; a beam grazing a cell corner may differ by
                # less than one cell.
                assert abs(f - slow) <= 0.05, (origin, a, f, slow)
                compared += 1
    assert compared > 150


def test_cast_is_exact_in_a_corridor_world() -> None:
    world = get_world("corridor")
    m = world.occupancy_map()
    rc = GridRaycaster(m)
    origin = np.array([20.0, 0.0])
    angles = np.deg2rad(np.array([90.0, -90.0, 45.0, 180.0 - 30.0]))
    d, kind = rc.cast(origin, angles, 20.0)
    # Walls at y = +-1 m exactly (the free rectangle's edges).
    np.testing.assert_allclose(d[:3], [1.0, 1.0, np.sqrt(2.0)], atol=1e-9)
    assert list(kind[:3]) == [1, 1, 1]
    np.testing.assert_allclose(d[3], 1.0 / np.sin(np.deg2rad(30.0)), atol=1e-9)


def test_laser_without_noise_matches_brute_force_and_mount() -> None:
    rng = np.random.default_rng(3)
    m = random_map(rng)
    cfg = LaserConfig(noise_std_m=0.0, dropout_prob=0.0, range_max_m=4.0, fov_deg=270.0,
                      step_deg=1.0, mount_x_m=0.2, mount_y_m=0.03, mount_yaw_deg=10.0)
    laser = LaserSim(cfg, GridRaycaster(m))
    pose = np.array([1.2, 3.9, 0.3])
    col, row = m.world_to_cell(pose[:2])
    assert m.free[row, col]
    ranges = laser.scan(pose, np.random.default_rng(0))
    assert ranges.dtype == np.float32 and ranges.size == 271
    lp = geo.se2_compose(pose, [0.2, 0.03, np.deg2rad(10.0)])
    for i in range(0, 271, 9):
        slow = brute_force_range(m, lp[:2], lp[2] + laser.angles[i], 4.0)
        if np.isinf(slow):
            assert np.isinf(ranges[i])
        else:
            assert abs(float(ranges[i]) - slow) <= 0.05


def test_noise_dropouts_and_no_return_encoding() -> None:
    world = get_world("corridor")
    rc = GridRaycaster(world.occupancy_map())
    pose = np.array([20.0, 0.0, 0.0])
    exact = LaserSim(LaserConfig(noise_std_m=0.0, dropout_prob=0.0, range_max_m=5.0), rc)
    truth = exact.true_ranges(pose)
    noisy = LaserSim(LaserConfig(noise_std_m=0.02, dropout_prob=0.05, range_max_m=5.0,
                                 no_return="max"), rc)
    rng = np.random.default_rng(11)
    res = []
    n_max = 0
    for _ in range(20):
        r = noisy.scan(pose, rng).astype(np.float64)
        ok = np.isfinite(truth) & (r < 5.0)
        res.append(r[ok] - truth[ok])
        n_max += int(np.sum(r == np.float32(5.0)))
        assert not np.any(np.isinf(r))
    res_all = np.concatenate(res)
    assert abs(res_all.std() - 0.02) < 0.002
    assert abs(res_all.mean()) < 0.002
    # Beams along the corridor see nothing within 5 m: the position along it is unobservable.
    assert np.sum(~np.isfinite(truth)) >= 20
    assert n_max > 20 * np.sum(~np.isfinite(truth))  # those plus the dropouts
    inf_laser = LaserSim(LaserConfig(noise_std_m=0.0, dropout_prob=0.0, range_max_m=5.0), rc)
    r_inf = inf_laser.scan(pose, rng)
    assert np.array_equal(np.isinf(r_inf), ~np.isfinite(truth))


def test_low_range_laser_never_sees_the_corridor_ends_on_the_straight() -> None:
    world = get_world("corridor")
    rc = GridRaycaster(world.occupancy_map())
    laser = LaserSim(LaserConfig(range_max_m=5.0, fov_deg=360.0, step_deg=0.25), rc)
    for x in np.arange(6.0, 33.0, 1.0):
        lp = geo.se2_compose(np.array([x, 0.0, 0.0]), laser.mount)
        _, kind = rc.cast(lp[:2], lp[2] + laser.angles, 5.0)
        # Every return comes from a side wall (constant y), none from an end (constant x).
        assert not np.any(kind == 0), x
    lp = np.array([15.0, 0.0, 0.0])
    _, kind = rc.cast(lp[:2], laser.angles, 20.0)
    assert np.any(kind == 0)  # the 20 m laser does see the corridor's start wall


def test_beam_layouts() -> None:
    amin, inc, n = beam_angles(LaserConfig(fov_deg=360.0, step_deg=1.0))
    assert n == 360 and amin == pytest.approx(-np.pi) and inc == pytest.approx(np.pi / 180)
    amin, inc, n = beam_angles(LaserConfig(fov_deg=270.0, step_deg=0.25))
    assert n == 1081 and amin == pytest.approx(-np.deg2rad(135.0))
