"""The AMCL loop: nav2's update gate, tracking in a simulated room, determinism, bad scans."""

import math

import numpy as np
import pytest

from tagloc_cli.maps import OccupancyMap
from tagloc_cli.mcl.amcl import Amcl, UpdateGate
from tagloc_cli.mcl.laser import LaserObservation
from tagloc_cli.mcl.params import AmclParams

RES = 0.05


def world():
    """6 m x 4 m room with an inner wall and a box, so that no two places look alike."""
    g = np.zeros((80, 120), dtype=np.int8)
    g[:2, :] = g[-2:, :] = 100
    g[:, :2] = g[:, -2:] = 100
    g[30:32, 40:90] = 100
    g[55:65, 20:28] = 100
    return OccupancyMap(grid=g, resolution_m=RES, origin=np.array([0.0, 0.0, 0.0]))


def simulate(m, pose, angles, max_range, rng):
    """Independent test ray cast: march 5 mm steps until an occupied cell."""
    steps = np.arange(0.0, max_range, 0.005)
    out = np.full(angles.size, np.inf)
    for i, a in enumerate(angles):
        pts = pose[:2] + steps[:, None] * [math.cos(pose[2] + a), math.sin(pose[2] + a)]
        cells = m.world_to_cell(pts)
        inside = m.in_bounds(cells)
        hit = ~inside
        hit[inside] = m.grid[cells[inside, 1], cells[inside, 0]] != 0
        j = np.flatnonzero(hit)
        if j.size:
            out[i] = steps[j[0]]
    return out + rng.normal(0, 0.01, angles.size)


def test_gate_is_nav2s_strict_per_axis_test():
    gate = UpdateGate(0.25, 0.2)
    assert not gate.should_update([0, 0, 0], [0.25, 0.25, 0.2])
    assert gate.should_update([0, 0, 0], [0.2501, 0, 0])
    assert gate.should_update([0, 0, 0], [0, -0.26, 0])
    assert not gate.should_update([0, 0, 3.1], [0, 0, -3.0])  # wrapped: 0.18 rad
    assert gate.should_update([0, 0, 3.0], [0, 0, -3.0])  # wrapped: 0.28 rad
    assert not gate.should_update([0, 0, 0], [0.2, 0.2, 0])  # 0.28 m away but per axis below


def test_the_gate_on_floats_agrees_with_the_gate():
    gate = UpdateGate(0.25, 0.2)
    rng = np.random.default_rng(4)
    a = rng.uniform([-1, -1, -4], [1, 1, 4], (2000, 3))
    b = a + rng.normal(0.0, [0.2, 0.2, 0.25], (2000, 3))
    b[:500, 2] = a[:500, 2] + rng.choice([-1, 1], 500) * (2 * np.pi - rng.uniform(0, 0.4, 500))  # wraps
    got = [gate.opens(tuple(x), tuple(y)) for x, y in zip(a.tolist(), b.tolist(), strict=True)]
    want = [gate.should_update(x, y) for x, y in zip(a, b, strict=True)]
    assert got == want and 200 < sum(got) < 1900


@pytest.mark.parametrize("kind", ["likelihood_field", "beam"])
def test_tracks_a_robot_driving_through_the_room(kind):
    m = world()
    rng = np.random.default_rng(0)
    params = AmclParams.from_mapping({"laser_model_type": kind, "max_particles": 800,
                                      "min_particles": 200, "update_min_d": 0.1,
                                      "update_min_a": 0.1, "alpha1": 0.05, "alpha2": 0.05,
                                      "alpha3": 0.05, "alpha4": 0.05})
    amcl = Amcl(params, m, np.random.default_rng(1))
    truth = np.array([1.0, 0.8, 0.0])
    amcl.initialize_gaussian(truth + np.array([0.25, -0.2, 0.15]), np.diag([0.1, 0.1, 0.05]))
    angles = np.linspace(-math.pi, math.pi, 120, endpoint=False)
    odom = np.array([5.0, -3.0, 1.0])  # odom frame differs from the map frame
    errors = []
    for i in range(70):
        v, w = 0.06, (0.04 if i < 40 else -0.05)
        truth = truth + np.array([v * math.cos(truth[2]), v * math.sin(truth[2]), w])
        odom_step = np.array([v, 0.0, w]) + rng.normal(0, [0.003, 0.003, 0.003])
        c, s = math.cos(odom[2]), math.sin(odom[2])
        odom = odom + np.array([c * odom_step[0] - s * odom_step[1],
                                s * odom_step[0] + c * odom_step[1], odom_step[2]])
        scan = LaserObservation(simulate(m, truth, angles, 6.0, rng), angles,
                                range_min_m=0.05, range_max_m=6.0)
        est = amcl.step(odom, scan)
        if est is not None:
            errors.append((np.hypot(*(est.pose[:2] - truth[:2])),
                           abs(math.remainder(est.pose[2] - truth[2], 2 * math.pi))))
    assert len(errors) >= 20
    last = np.array(errors[-10:])
    assert last[:, 0].max() < 0.12 and last[:, 1].max() < 0.08


def test_same_seed_same_run_and_bad_scans_do_not_crash():
    m = world()

    def run(seed):
        amcl = Amcl(AmclParams.from_mapping({"max_particles": 300, "min_particles": 100}), m,
                    np.random.default_rng(seed))
        amcl.initialize_gaussian([2.0, 1.0, 0.3])
        angles = np.linspace(-1.5, 1.5, 50)
        out = []
        for i in range(6):
            ranges = np.full(50, np.nan) if i == 2 else np.linspace(0.5, 3.0, 50)
            ranges[::7] = np.inf
            est = amcl.step([0.3 * i, 0.0, 0.0], LaserObservation(ranges, angles, range_max_m=5.0))
            if i == 2:
                assert est is not None and not amcl.last_info.laser_used
                assert not amcl.last_info.resampled
            out.append(amcl.filter.poses.copy())
        return out

    a, b = run(3), run(3)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_first_scan_updates_without_motion_then_gate_holds():
    m = world()
    amcl = Amcl(AmclParams(), m, np.random.default_rng(0))
    amcl.initialize_gaussian([2.0, 1.0, 0.0])
    scan = LaserObservation(np.full(30, 2.0), np.linspace(-1, 1, 30), range_max_m=5.0)
    before = amcl.filter.poses.copy()
    assert amcl.step([10.0, 10.0, 0.0], scan) is not None
    assert amcl.last_info.resampled
    assert amcl.filter.n <= before.shape[0]
    assert amcl.step([10.1, 10.0, 0.0], scan) is None  # 0.1 m < update_min_d
    assert amcl.step([10.1, 10.0, 0.0], scan, force=True) is not None


def test_global_initialisation_covers_free_space():
    m = world()
    amcl = Amcl(AmclParams(), m, np.random.default_rng(0))
    amcl.initialize_global()
    cells = m.world_to_cell(amcl.filter.poses[:, :2])
    assert np.all(m.grid[cells[:, 1], cells[:, 0]] == 0)
    assert amcl.filter.n == 2000


def test_free_space_sampler_finds_the_free_cells_on_its_first_draw_once_per_map(monkeypatch):
    """The free cells are computed when a sampler first draws (never for a run from a known pose
    without recovery), once per map object whatever the number of samplers (a map cached by a
    worker keeps them), read-only, and the draws are those of the cells computed up front."""
    from tagloc_cli.mcl.amcl import make_free_space_sampler

    m = world()
    rows, cols = np.nonzero(m.free)
    eager = m.cell_to_world(np.stack([cols, rows], axis=-1))
    calls = []
    build = OccupancyMap._free_cells_world
    monkeypatch.setattr(OccupancyMap, "_free_cells_world",
                        lambda self: calls.append(id(self)) or build(self))
    amcl = Amcl(AmclParams(), m, np.random.default_rng(0))
    amcl.initialize_gaussian([1.0, 1.0, 0.0])
    assert calls == []
    amcl.initialize_global()
    assert calls == [id(m)]
    sample = make_free_space_sampler(m)
    got = [sample(50, np.random.default_rng(3)) for _ in range(2)]
    Amcl(AmclParams(), m, np.random.default_rng(0)).initialize_global()
    assert calls == [id(m)]
    cells = m.free_cells_world()
    assert not cells.flags.writeable and np.array_equal(cells, eager)
    rng = np.random.default_rng(3)
    pick = rng.integers(0, eager.shape[0], size=50)
    yaw = rng.random(50) * (2.0 * math.pi) - math.pi
    assert np.array_equal(got[0], np.column_stack([eager[pick], yaw]))
    assert np.array_equal(got[0], got[1])
    got[0][:, :2] = 0.0  # a draw is the caller's own copy
    assert np.array_equal(m.free_cells_world(), eager)
    other = world()
    make_free_space_sampler(other)(1, np.random.default_rng(0))
    assert calls == [id(m), id(other)]
