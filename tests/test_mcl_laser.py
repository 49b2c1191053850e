"""Laser models against loop-based references of nav2's formulas; the ray caster against a
cell-by-cell Bresenham walk written from map_range.c's description."""

import math

import numpy as np
import pytest

from tagloc_cli.errors import ParamError
from tagloc_cli.maps import OccupancyMap
from tagloc_cli.mcl.laser import (
    LaserObservation,
    LikelihoodFieldModel,
    LikelihoodFieldProbModel,
    laser_origins,
    prepare_scan,
)
from tagloc_cli.mcl.laser_beam import BeamModel
from tagloc_cli.mcl.params import AmclParams
from tagloc_cli.mcl.raycast import RangeCaster

RES = 0.1


def room(with_unknown=True):
    """4 m x 3 m room (walls 100), a pillar, an unknown patch, an opening to unknown outside."""
    g = np.full((34, 44), -1, dtype=np.int8)
    g[2:32, 2:42] = 100
    g[3:31, 3:41] = 0
    g[12:16, 20:23] = 100  # pillar
    if with_unknown:
        g[25:28, 8:12] = -1  # unknown patch inside
        g[31, 30:34] = 0  # a hole in the top wall: rays escape to the unknown ring / edge
        g[32:34, 30:34] = 0
    return OccupancyMap(grid=g, resolution_m=RES, origin=np.array([-0.3, -0.2, 0.0]))


def ref_range(m, x, y, angle, max_range):
    """Bresenham from the origin cell to the cell at max_range, one cell past it, as map_range.c."""
    res = m.resolution_m
    g = m.world_to_grid(np.array([x, y]))
    x0, y0 = math.floor(g[0]), math.floor(g[1])
    e = m.world_to_grid(np.array([x + max_range * math.cos(angle), y + max_range * math.sin(angle)]))
    x1, y1 = math.floor(e[0]), math.floor(e[1])
    steep = abs(y1 - y0) > abs(x1 - x0)
    if steep:
        x0, y0, x1, y1 = y0, x0, y1, x1
    dx, dy = abs(x1 - x0), abs(y1 - y0)
    xs = 1 if x0 < x1 else -1
    ys = 1 if y0 < y1 else -1

    def blocked(a, b):
        cx, cy = (b, a) if steep else (a, b)
        return not (0 <= cx < m.cols and 0 <= cy < m.rows) or m.grid[cy, cx] != 0

    xx, yy, err = x0, y0, 0
    if blocked(xx, yy):
        return 0.0
    while xx != x1 + xs:
        xx += xs
        err += dy
        if 2 * err >= dx:
            yy += ys
            err -= dx
        if blocked(xx, yy):
            return math.hypot(xx - x0, yy - y0) * res
    return max_range


def free_poses(m, rng, n, jitter_m=0.0):
    """``n`` laser positions on free cells' centres of ``m`` (moved by up to ``jitter_m``) and
    headings uniform in [-pi, pi): the rays the caster tests start from."""
    free = m.free_cells_world()
    xy = free[rng.integers(0, len(free), n)]
    if jitter_m:
        xy = xy + rng.uniform(-jitter_m, jitter_m, (n, 2))
    return xy, rng.uniform(-np.pi, np.pi, n)

def test_raycaster_equals_bresenham_walk():
    m = room()
    rc = RangeCaster(m)
    rng = np.random.default_rng(0)
    n = 1500
    xy = np.column_stack([rng.uniform(-0.6, 4.5, n), rng.uniform(-0.5, 3.5, n)])
    free = m.free_cells_world()
    xy[: n // 2] = free[rng.integers(0, len(free), n // 2)] + rng.uniform(-0.05, 0.05, (n // 2, 2))
    yaw = rng.uniform(-np.pi, np.pi, n)
    yaw[:200] = rng.integers(0, 8, 200) * np.pi / 4  # axis-aligned and diagonal rays
    for max_range in (0.35, 1.7, 8.0):
        got = rc.cast(xy, yaw, np.array([0.0, 1.3]), max_range)
        for i in range(n):
            for j, b in enumerate((0.0, 1.3)):
                assert got[i, j] == pytest.approx(ref_range(m, xy[i, 0], xy[i, 1], yaw[i] + b,
                                                            max_range), abs=1e-9), (i, j)


def test_raycaster_on_a_rotated_map():
    base = room()
    m = OccupancyMap(grid=base.grid, resolution_m=RES, origin=np.array([1.0, -2.0, 0.7]))
    rc = RangeCaster(m)
    rng = np.random.default_rng(5)
    xy, yaw = free_poses(m, rng, 300)
    got = rc.cast(xy, yaw, np.array([0.0]), 6.0)[:, 0]
    want = [ref_range(m, *xy[i], yaw[i], 6.0) for i in range(300)]
    np.testing.assert_allclose(got, want, atol=1e-9)


def _scan(ranges, angles, **kw):
    return LaserObservation(np.asarray(ranges, float), np.asarray(angles, float), **kw)


def ref_lf(m, params, poses, scan, prob=False):
    """nav2 likelihood_field / likelihood_field_prob sensorFunction, one particle at a time."""
    prep = prepare_scan(scan, params, "ceil" if prob else "floor")
    dist = m.distance_field_m(params.laser_likelihood_max_dist)
    denom = 2 * params.sigma_hit**2
    out = []
    for x, y, yaw in poses:
        c, s = math.cos(yaw), math.sin(yaw)
        lx = x + c * prep.offset_xy[0] - s * prep.offset_xy[1]
        ly = y + s * prep.offset_xy[0] + c * prep.offset_xy[1]
        p, logp = 1.0, 0.0
        for r, b in zip(prep.ranges_m, prep.bearings_rad, strict=True):
            if r >= prep.range_max_m or r != r:
                continue
            hx, hy = lx + r * math.cos(yaw + b), ly + r * math.sin(yaw + b)
            col, row = m.world_to_cell(np.array([hx, hy]))
            z = (dist[row, col] if 0 <= col < m.cols and 0 <= row < m.rows
                 else params.laser_likelihood_max_dist)
            pz = params.z_hit * math.exp(-z * z / denom) + params.z_rand / prep.range_max_m
            p += pz**3
            logp += math.log(pz)
        out.append(logp if prob else math.log(p))
    return np.array(out)


def ref_beam(m, params, poses, scan):
    prep = prepare_scan(scan, params, "floor")
    out = []
    for x, y, yaw in poses:
        c, s = math.cos(yaw), math.sin(yaw)
        lx = x + c * prep.offset_xy[0] - s * prep.offset_xy[1]
        ly = y + s * prep.offset_xy[0] + c * prep.offset_xy[1]
        p = 1.0
        for r, b in zip(prep.ranges_m, prep.bearings_rad, strict=True):
            if r != r:
                continue
            mr = ref_range(m, lx, ly, yaw + b, prep.range_max_m)
            z = r - mr
            pz = params.z_hit * math.exp(-z * z / (2 * params.sigma_hit**2))
            if z < 0:
                pz += params.z_short * params.lambda_short * math.exp(-params.lambda_short * r)
            if r == prep.range_max_m:
                pz += params.z_max
            if r < prep.range_max_m:
                pz += params.z_rand / prep.range_max_m
            p += pz**3
        out.append(math.log(p))
    return np.array(out)


def _setup(n=40, seed=1):
    m = room()
    rng = np.random.default_rng(seed)
    truth = np.array([1.1, 0.9, 0.4])
    poses = truth + rng.normal(0, [0.3, 0.3, 0.3], (n, 3))
    poses[0] = truth
    angles = np.linspace(-2.5, 2.5, 181)
    laser = np.array([0.1, 0.05, 0.2])
    origin = truth[:2] + np.array([math.cos(truth[2]) * 0.1 - math.sin(truth[2]) * 0.05,
                                   math.sin(truth[2]) * 0.1 + math.cos(truth[2]) * 0.05])
    rc = RangeCaster(m)
    ranges = rc.cast(origin[None], np.array([truth[2] + laser[2]]), angles, 3.5)[0]
    ranges = ranges + rng.normal(0, 0.01, ranges.size)
    ranges[5] = np.nan
    ranges[17] = np.inf
    ranges[29] = 0.01  # below range_min: becomes range_max (nav2)
    scan = _scan(ranges, angles, laser_pose_in_base=laser, range_min_m=0.05, range_max_m=3.5)
    return m, poses, scan


def _normalized(ll):
    w = np.exp(ll - ll.max())
    return w / w.sum()


@pytest.mark.parametrize("kind", ["likelihood_field", "likelihood_field_prob", "beam"])
def test_models_match_reference_and_prefer_the_true_pose(kind):
    m, poses, scan = _setup()
    params = AmclParams.from_mapping({"laser_model_type": kind, "max_beams": 30})
    if kind == "beam":
        model = BeamModel(params, m)
        got = model.log_likelihood(poses, scan)
        want = ref_beam(m, params, poses, scan)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    else:
        prob = kind == "likelihood_field_prob"
        model = LikelihoodFieldProbModel(params, m) if prob else LikelihoodFieldModel(params, m)
        got = model.log_likelihood(poses, scan)
        want = ref_lf(m, params, poses, scan, prob=prob)
        # the field is float32 as nav2's occ_dist; sums in float64
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(_normalized(got), _normalized(want), rtol=1e-4, atol=1e-9)
    assert np.argmax(got) == 0  # the true pose wins
    shifted = poses[0] + np.array([[0.3, 0, 0], [0, -0.3, 0], [0, 0, 0.3]])
    sh = model.log_likelihood(shifted, scan)
    assert np.all(got[0] > sh)


def test_range_rules_and_subsampling():
    params = AmclParams.from_mapping({"laser_max_range": 2.0, "laser_min_range": 0.3, "max_beams": 5})
    scan = _scan([0.1, 0.2, 0.5, 3.0, np.nan, 1.0, 1.5, 0.25, 1.9], np.arange(9) * 0.1,
                 range_min_m=0.05, range_max_m=10.0)
    prep = prepare_scan(scan, params, "floor")  # step (9 - 1) / (5 - 1) = 2: beams 0 2 4 6 8
    assert prep.range_max_m == 2.0
    np.testing.assert_allclose(prep.bearings_rad, [0.0, 0.2, 0.4, 0.6, 0.8])
    np.testing.assert_array_equal(prep.ranges_m[[0, 1, 3, 4]], [2.0, 0.5, 1.5, 1.9])
    assert np.isnan(prep.ranges_m[2])
    prep = prepare_scan(scan, params, "ceil")  # step ceil(9 / 5) = 2 too; with 11 beams: 3
    assert prep.ranges_m.size == 5
    assert prepare_scan(_scan(np.ones(11), np.arange(11.0)), params, "ceil").ranges_m.size == 4


def test_unusable_scans_return_none():
    m = room()
    poses = np.array([[1.0, 1.0, 0.0]])
    nan_scan = _scan(np.full(10, np.nan), np.linspace(-1, 1, 10), range_max_m=4.0)
    inf_scan = _scan(np.full(10, np.inf), np.linspace(-1, 1, 10), range_max_m=4.0)
    for kind in ("likelihood_field", "likelihood_field_prob", "beam"):
        params = AmclParams.from_mapping({"laser_model_type": kind})
        model = (BeamModel(params, m) if kind == "beam" else
                 LikelihoodFieldProbModel(params, m) if kind == "likelihood_field_prob"
                 else LikelihoodFieldModel(params, m))
        assert model.log_likelihood(poses, nan_scan) is None
        if kind != "beam":  # all beyond range_max: the likelihood field skips them all
            assert model.log_likelihood(poses, inf_scan) is None


def test_beam_skipping_drops_beams_most_particles_disagree_with():
    m = room(with_unknown=False)
    rng = np.random.default_rng(4)
    truth = np.array([1.0, 2.0, 0.0])
    poses = truth + rng.normal(0, [0.02, 0.02, 0.01], (200, 3))
    angles = np.linspace(-1.5, 1.5, 40)
    ranges = RangeCaster(m).cast(truth[None, :2], np.array([0.0]), angles, 5.0)[0]
    person = slice(17, 23)
    ranges[person] = 0.5  # a person in front of the laser: short readings, far from any wall
    scan = _scan(ranges, angles, range_max_m=5.0)
    params = AmclParams.from_mapping({"laser_model_type": "likelihood_field_prob",
                                      "do_beamskip": True, "max_beams": 40})
    model = LikelihoodFieldProbModel(params, m)
    skipped = model.log_likelihood(poses, scan, converged=True)
    mask = model.last_beam_mask
    assert not mask[person].any() and mask[:17].all() and mask[23:].all()
    full = model.log_likelihood(poses, scan, converged=False)
    assert model.last_beam_mask.all()
    assert np.all(skipped > full)  # the disagreeing beams no longer penalize
    # too many disagreeing beams: nav2 falls back to integrating all of them
    bad = ranges.copy()
    bad[:38] = 0.5
    model.log_likelihood(poses, _scan(bad, angles, range_max_m=5.0), converged=True)
    assert model.last_beam_mask.all()


def test_infinite_range_max():
    m = room()
    poses = np.array([[1.0, 1.0, 0.0], [1.5, 1.2, 0.3]])
    scan = _scan(np.full(10, 1.0), np.linspace(-1, 1, 10), range_max_m=np.inf)
    params = AmclParams.from_mapping({"laser_max_range": -1.0})
    ll = LikelihoodFieldModel(params, m).log_likelihood(poses, scan)
    assert ll is not None and np.all(np.isfinite(ll))
    with pytest.raises(ParamError, match="laser_max_range"):
        BeamModel(params, m).log_likelihood(poses, scan)
    # the default laser_max_range (100 m) caps it, as nav2
    assert np.all(np.isfinite(BeamModel(AmclParams(), m).log_likelihood(poses, scan)))


def _mount_formula(poses, offset_xy):
    """The laser's world position by the mount formula, without laser_origins' shortcut."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return np.column_stack([poses[:, 0] + c * offset_xy[0] - s * offset_xy[1],
                            poses[:, 1] + s * offset_xy[0] + c * offset_xy[1]])


def test_laser_origins_of_a_laser_at_the_base_origin_and_its_users(monkeypatch):
    """Offset (0, 0): the poses' x, y as a read-only view (the formula's values but for a zero's
    sign; x, y kept for a non-finite yaw where the formula gives NaN); otherwise the formula. The
    likelihood field's end-point cells and sums (rotated map too) are the formula's."""
    import tagloc_cli.mcl.laser as laser_mod

    rng = np.random.default_rng(8)
    poses = np.column_stack([rng.uniform(0.2, 3.8, 200), rng.uniform(0.2, 2.8, 200),
                             rng.uniform(-4, 4, 200)])
    poses[:3] = [[0.0, -0.0, 0.3], [1.0, 1.0, np.nan], [1.2, 1.1, -np.inf]]
    with np.errstate(invalid="ignore"):
        want = _mount_formula(poses, np.zeros(2))
    got = laser_origins(poses, np.zeros(2))
    assert not got.flags.writeable and np.shares_memory(got, poses)
    np.testing.assert_array_equal(got, poses[:, :2])
    finite = np.r_[0, 3:200]
    np.testing.assert_array_equal(got[finite], want[finite])  # ==: a zero's sign may differ
    assert np.isnan(want[1:3]).all()
    off = np.array([0.12, -0.05])
    with np.errstate(invalid="ignore"):
        np.testing.assert_array_equal(laser_origins(poses, off), _mount_formula(poses, off))
    scan = _scan(rng.uniform(0.2, 4.0, 30), np.linspace(-2, 2, 30), range_max_m=5.0)
    p = poses[finite]
    for origin in ([-0.3, -0.2, 0.0], [1.0, -2.0, 0.7]):
        m = OccupancyMap(grid=room().grid, resolution_m=RES, origin=np.array(origin))
        model = LikelihoodFieldModel(AmclParams(max_beams=30), m)
        prep = prepare_scan(scan, model.params)
        beams = model.usable_beams(prep)
        got_idx = model._lookup.flat_indices(p, prep, beams)
        got_ll = model.log_likelihood(p, scan)
        monkeypatch.setattr(laser_mod, "laser_origins", _mount_formula)
        np.testing.assert_array_equal(got_idx, model._lookup.flat_indices(p, prep, beams))
        np.testing.assert_array_equal(got_ll, model.log_likelihood(p, scan))
        monkeypatch.undo()


def test_unrotated_shortcuts_give_the_general_paths_ranges():
    """On an unrotated map the caster's cells skip world_to_grid's 1 dx + 0 dy, and a laser at
    the base origin skips laser_origins' + c 0 - s 0: both change at most a zero's sign (or a
    non-finite coordinate's NaN), which no range depends on. Against the general paths on the
    same poses: signed zeros, off-map and non-finite poses, NaN yaws."""
    rng = np.random.default_rng(21)
    bearings = np.linspace(-np.pi, np.pi, 24, endpoint=False)
    # room()'s own origin too: a mistake in the shortcut's origin subtraction shows there
    for origin in ([-0.3, -0.2, 0.0], [0.0, 0.0, 0.0]):
        m = OccupancyMap(grid=room().grid, resolution_m=RES, origin=np.array(origin))
        xy, yaw = free_poses(m, rng, 300, jitter_m=0.04)
        xy[:4] = [[-0.0, 1.0], [0.0, -0.0], [1e-300, -1e-300], [4.5, 3.5]]  # zeros, a corner, off
        xy[4:9] = [[np.nan, 1.0], [1.0, np.inf], [-np.inf, 1.0], [1.0, 1.0], [1.2, 1.1]]
        xy[9:11] = [[origin[0], origin[1]], [-origin[0], -origin[1]]]  # a zero dx and dy
        rc = RangeCaster(m)
        with np.errstate(invalid="ignore"):
            cells = rc.to_cells(xy)
            general = m.world_to_grid(xy)
        general[..., 0] -= rc._c0
        general[..., 1] -= rc._r0
        ok = np.isfinite(general).all(axis=1)
        assert ok.sum() == 297
        np.testing.assert_array_equal(cells[ok], general[ok])  # ==: a zero's sign may differ
        assert not np.isfinite(cells[~ok]).all(axis=1).any()  # still off the map

    # the general cells (world_to_grid) give the same ranges as the shortcut's
    got = rc.cast(xy, yaw, bearings, 5.0)
    rc.to_cells = lambda p: general.copy()  # type: ignore[method-assign]
    np.testing.assert_array_equal(got, rc.cast(xy, yaw, bearings, 5.0))
    assert np.all(got[4:7] == 0.0)  # non-finite poses read 0, as off-map ones

    # the beam model with the laser at the base origin (laser_origins: the poses' x, y): the
    # ranges of the mount formula's origins (a non-finite yaw's NaN origin reads 0, and so does
    # the caster's guard for the finite one laser_origins keeps)
    yaw[7:9] = [np.nan, np.inf]
    params = AmclParams(max_beams=24)
    model = BeamModel(params, m)
    poses = np.column_stack([xy, yaw])
    scan = _scan(rng.uniform(0.2, 4.0, 24), bearings, range_max_m=5.0)
    prep, beams, obs, rmax = model.beams_used(scan)
    assert not prep.offset_xy.any()
    sums = model._pz_cubed_sums(obs, rmax)
    with np.errstate(invalid="ignore"):
        want = model.caster.cast_reduce(_mount_formula(poses, prep.offset_xy), poses[:, 2],
                                        prep.bearings_rad[beams], rmax, sums,
                                        obs + params.beam_cutoff_sigmas * params.sigma_hit)
        np.testing.assert_array_equal(model.cast(poses, prep, beams, obs, rmax, sums), want)


def test_raycaster_reads_zero_for_a_non_finite_yaw_without_casting_it(monkeypatch):
    """A ray from a free cell at a NaN or infinite yaw has no direction: the caster reads 0
    (as nav2's NaN origin did) instead of walking it. Such a ray never reaches the block caster
    (whose walk would not end on it: the spy fails the test instead of letting it hang), so every
    user of the caster (the beam models, and any other caller of RangeCaster) is covered."""
    g = np.zeros((20, 20), dtype=np.int8)
    g[0, :] = g[-1, :] = g[:, 0] = g[:, -1] = 100
    m = OccupancyMap(grid=g, resolution_m=RES, origin=np.array([0.0, 0.0, 0.0]))
    rc = RangeCaster(m)
    seen = []
    block = rc._cast_block

    def spy(g_, x0, y0, gyaw, *args):
        seen.append(gyaw.copy())
        assert np.isfinite(gyaw).all(), "a non-finite yaw reached the block caster"
        return block(g_, x0, y0, gyaw, *args)

    monkeypatch.setattr(rc, "_cast_block", spy)
    xy = np.array([[1.0, 1.0], [1.05, 0.95], [1.0, 1.0], [1.0, 1.0]])
    yaw = np.array([np.nan, np.inf, 0.0, -np.inf])
    bearings = np.linspace(-np.pi, np.pi, 8, endpoint=False)
    got = rc.cast(xy, yaw, bearings, 5.0)
    assert np.all(got[[0, 1, 3]] == 0.0)
    want = [ref_range(m, 1.0, 1.0, b, 5.0) for b in bearings]
    np.testing.assert_allclose(got[2], want, atol=1e-9)  # the finite yaw is cast as before
    sums = rc.cast_reduce(xy, yaw, bearings, 5.0, lambda r: r.sum(axis=1))
    np.testing.assert_array_equal(sums, got.sum(axis=1))
    assert len(seen) == 2 and all(s.shape == (1,) for s in seen)  # the finite row alone


def test_raycaster_blocks_and_chunks_do_not_change_results(monkeypatch):
    from tagloc_cli.mcl import raycast

    m = room()
    rng = np.random.default_rng(9)
    xy, yaw = free_poses(m, rng, 400)
    bearings = np.linspace(-2, 2, 7)
    limit = rng.uniform(0.2, 3.0, 7)
    want = RangeCaster(m).cast(xy, yaw, bearings, 4.0, limit)
    monkeypatch.setattr(raycast, "_BLOCK_RAYS", 50)
    monkeypatch.setattr(raycast, "_SETUP_CHUNK", 20)
    got = RangeCaster(m).cast(xy, yaw, bearings, 4.0, limit)
    np.testing.assert_array_equal(got, want)
    # truncated rays report max_range only beyond their limit; shorter hits are exact
    full = RangeCaster(m).cast(xy, yaw, bearings, 4.0)
    short = full <= limit[None, :]
    np.testing.assert_array_equal(got[short], full[short])
    assert np.all(got[~short] >= np.minimum(full[~short], 4.0))


def test_cast_reduce_equals_reduce_of_cast_and_chunks_smaller_than_a_scan(monkeypatch):
    from tagloc_cli.mcl import raycast

    m = room()
    rng = np.random.default_rng(12)
    xy, yaw = free_poses(m, rng, 300)
    xy[:5] = [[-5.0, -5.0], [1.95, 1.35], [2.05, 1.45], [0.85, 2.35], [100.0, 0.0]]  # off / in walls
    bearings = np.linspace(-3.0, 3.0, 11)
    limit = rng.uniform(0.2, 3.0, 11)
    rc = RangeCaster(m)
    want = rc.cast(xy, yaw, bearings, 4.0, limit)
    assert np.all(want[0] == 0.0) and np.all(want[4] == 0.0)  # a laser off the map reads 0

    def reduce(r):
        return (r * np.arange(1.0, 12.0)).sum(axis=1)

    np.testing.assert_array_equal(rc.cast_reduce(xy, yaw, bearings, 4.0, reduce, limit),
                                  reduce(want))
    # chunks of fewer rays than one particle has, and blocks of a few particles
    monkeypatch.setattr(raycast, "_SETUP_CHUNK", 4)
    monkeypatch.setattr(raycast, "_BLOCK_RAYS", 30)
    np.testing.assert_array_equal(RangeCaster(m).cast(xy, yaw, bearings, 4.0, limit), want)
    np.testing.assert_array_equal(RangeCaster(m).cast_reduce(xy, yaw, bearings, 4.0, reduce, limit),
                                  reduce(want))


def test_raycaster_walk_of_the_last_rays_equals_the_passes(monkeypatch):
    """The cell-by-cell walk that finishes the last rays reaches the passes' steps: walking
    (almost) every ray, in windows of a few cells, changes no range; with limits too."""
    from tagloc_cli.mcl import raycast

    m = room()
    rng = np.random.default_rng(21)
    xy, yaw = free_poses(m, rng, 500, jitter_m=0.05)
    bearings = np.linspace(-3.0, 3.0, 9)
    limit = rng.uniform(0.2, 3.0, 9)
    monkeypatch.setattr(raycast, "_WALK_RAYS", 0)
    want = RangeCaster(m).cast(xy, yaw, bearings, 6.0)
    want_lim = RangeCaster(m).cast(xy, yaw, bearings, 6.0, limit)
    monkeypatch.setattr(raycast, "_WALK_RAYS", 10**6)
    monkeypatch.setattr(raycast, "_CHUNK_PASSES", 1)
    for steps in (1, 3, 128):
        monkeypatch.setattr(raycast, "_WALK_STEPS", steps)
        np.testing.assert_array_equal(RangeCaster(m).cast(xy, yaw, bearings, 6.0), want)
        np.testing.assert_array_equal(RangeCaster(m).cast(xy, yaw, bearings, 6.0, limit), want_lim)
    for i in range(0, 500, 50):  # and the passes against the cell-by-cell reference
        for j, b in enumerate(bearings):
            assert want[i, j] == pytest.approx(ref_range(m, xy[i, 0], xy[i, 1], yaw[i] + b, 6.0),
                                               abs=1e-9)


def test_raycaster_with_fewer_cones_gives_the_same_ranges(monkeypatch):
    """A map too large for the table budget gets fewer cones (COARSE_QS): the same ranges."""
    from tagloc_cli.mcl import raycast_tables

    m = room()
    rng = np.random.default_rng(4)
    xy, yaw = free_poses(m, rng, 300, jitter_m=0.05)
    bearings = np.linspace(-3.0, 3.0, 7)
    full = RangeCaster(m)
    want = full.cast(xy, yaw, bearings, 6.0)
    cells = full.nbytes // (8 * len(full.cone_qs))
    for qs in raycast_tables.COARSE_QS:
        monkeypatch.setattr(raycast_tables, "TABLE_BUDGET_BYTES", 8 * cells * len(qs))
        rc = RangeCaster(m)
        assert rc.cone_qs == qs
        np.testing.assert_array_equal(rc.cast(xy, yaw, bearings, 6.0), want)


def test_raycaster_refuses_rays_longer_than_its_step_counter():
    m = OccupancyMap(grid=np.zeros((20, 20), dtype=np.int8), resolution_m=1e-4)
    with pytest.raises(ParamError, match="laser_max_range"):
        RangeCaster(m).cast(np.array([[1e-3, 1e-3]]), np.zeros(1), np.zeros(1), 200.0)


def test_beam_model_sums_match_the_plain_formula_bit_for_bit():
    m, _, scan = _setup(n=300, seed=3)
    params = AmclParams.from_mapping({"laser_model_type": "beam", "max_beams": 60})
    model = BeamModel(params, m)
    model.exact = True  # numpy's exp: the plain formula's
    prep = prepare_scan(scan, params, "floor")
    obs = prep.ranges_m[np.isfinite(prep.ranges_m)]
    rng = np.random.default_rng(0)
    expected = obs[None, :] + rng.normal(0, 0.3, (300, obs.size))
    expected[:, :4] = obs[:4]  # exact matches: z == 0 is neither short nor long
    expected[:, 4] = prep.range_max_m
    sums = model._pz_cubed_sums(obs, prep.range_max_m)
    np.testing.assert_array_equal(sums(expected[:7]), model.pz_cubed(obs, expected[:7],
                                                                     prep.range_max_m).sum(axis=1))
    np.testing.assert_array_equal(sums(expected), model.pz_cubed(obs, expected,
                                                                 prep.range_max_m).sum(axis=1))


def test_fast_exp_is_within_3_ulp_of_numpys_in_place_with_its_special_values():
    from tagloc_cli.mcl.laser_beam import fast_exp

    rng = np.random.default_rng(4)
    x = np.concatenate([rng.uniform(-745.0, 709.0, 20000), rng.uniform(-5.0, 0.0, 20000),
                        [0.0, -0.0, -1e-300, -708.5, -744.0, -746.0, -1e6, 709.7, 710.0,
                         np.inf, -np.inf, np.nan]])
    buf = np.concatenate([x, [1.5]])
    view = buf[:-1]  # a view into a larger buffer, as _pz_pass's
    with np.errstate(over="ignore"):
        want = np.exp(x)
    assert fast_exp(view) is view
    assert buf[-1] == 1.5  # nothing written past the view
    np.testing.assert_array_equal(np.isnan(view), np.isnan(want))
    np.testing.assert_array_equal(view[np.isinf(want)], want[np.isinf(want)])
    fin = np.isfinite(want) & (want > 0)
    ulps = np.abs(view[fin] - want[fin]) / np.spacing(want[fin])
    assert ulps.max() <= 3.0
    assert np.all(view[want == 0.0] == 0.0)
    assert fast_exp(np.zeros(0)).size == 0


def test_beam_models_fast_exp_stays_within_rounding_of_the_exact_path():
    """The default (cv2) exp and ``exact = True`` (numpy's) give the same pz sums and log
    likelihoods to rounding, for nav2's beam model and the tempered one's per-beam path."""
    from tagloc_cli.mcl.laser_tempered import BeamTemperedModel

    m, poses, scan = _setup(n=300, seed=3)
    for cls, kw in ((BeamModel, {"laser_model_type": "beam"}),
                    (BeamTemperedModel, {"laser_model_type": "beam_tempered", "z_rand": 0.0})):
        params = AmclParams.from_mapping({"max_beams": 60, **kw})
        fast, exact = cls(params, m), cls(params, m)
        exact.exact = True
        got, want = fast.log_likelihood(poses, scan), exact.log_likelihood(poses, scan)
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)
    prep = prepare_scan(scan, params, "floor")
    obs = prep.ranges_m[np.isfinite(prep.ranges_m)]
    expected = np.abs(obs[None, :] + np.random.default_rng(0).normal(0, 0.3, (300, obs.size)))
    bm = BeamModel(AmclParams.from_mapping({"laser_model_type": "beam", "max_beams": 60}), m)
    fast_sums = bm._pz_cubed_sums(obs, prep.range_max_m)(expected)
    bm.exact = True
    exact_sums = bm._pz_cubed_sums(obs, prep.range_max_m)(expected)
    np.testing.assert_allclose(fast_sums, exact_sums, rtol=1e-14)
    assert not np.array_equal(fast_sums, exact_sums)  # the fast path is a different exp


@pytest.mark.parametrize("kind", ["likelihood_field", "likelihood_field_prob", "beam"])
def test_rotated_laser_mount_scans_from_the_simulator_peak_at_the_true_pose(kind):
    """The simulator's own ray casting (exact faces, not cells) and mount convention: a laser
    turned 30 degrees and offset sideways must weigh the true yaw highest, not yaw +- 2 mounts."""
    from tagloc_cli.sim.config import LaserConfig
    from tagloc_cli.sim.laser import LaserSim
    from tagloc_cli.sim.raycast import GridRaycaster

    coarse = room(with_unknown=False)
    # the same room on 2.5 cm cells: the likelihoods are cell-quantized, and this keeps that
    # quantization (a cell over a few metres) well below the tolerance
    m = OccupancyMap(grid=np.kron(coarse.grid, np.ones((4, 4), dtype=np.int8)),
                     resolution_m=RES / 4, origin=coarse.origin)
    cfg = LaserConfig(fov_deg=270.0, step_deg=1.0, range_max_m=6.0, noise_std_m=0.0,
                      dropout_prob=0.0, mount_x_m=0.15, mount_y_m=0.1, mount_yaw_deg=30.0)
    sim = LaserSim(cfg, GridRaycaster(m))
    truth = np.array([1.2, 0.8, 0.7])
    ranges = sim.scan(truth, np.random.default_rng(0)).astype(np.float64)
    mount = sim.mount
    scan = LaserObservation.from_scan(ranges, sim.angle_min, sim.angle_inc, cfg.range_min_m,
                                      cfg.range_max_m, mount)
    params = AmclParams.from_mapping({"laser_model_type": kind, "max_beams": 90,
                                      "sigma_hit": 0.05})
    model = (BeamModel(params, m) if kind == "beam" else
             LikelihoodFieldProbModel(params, m) if kind == "likelihood_field_prob"
             else LikelihoodFieldModel(params, m))
    dyaw = np.linspace(-1.2, 1.2, 481)  # covers +-2 mounts
    poses = np.tile(truth, (dyaw.size, 1))
    poses[:, 2] += dyaw
    ll = model.log_likelihood(poses, scan)
    assert abs(dyaw[np.argmax(ll)]) <= 0.03
    # and the mount's sign matters: mirrored, the scan no longer fits
    wrong = LaserObservation.from_scan(ranges, sim.angle_min, sim.angle_inc, cfg.range_min_m,
                                       cfg.range_max_m, mount * np.array([1.0, -1.0, -1.0]))
    assert model.log_likelihood(truth[None], wrong)[0] < ll.max()


def test_range_limits_follow_nav2_and_survive_a_zero_range_max():
    from tagloc_cli.mcl.laser import range_limits

    assert range_limits(0.05, 12.0, AmclParams()) == (0.05, 12.0)  # laser_max_range 100 > 12
    assert range_limits(0.05, 12.0, AmclParams(laser_max_range=8.0, laser_min_range=0.2)) == (0.2, 8.0)
    assert range_limits(0.05, 0.0, AmclParams()) == (0.05, 100.0)  # driver bug: no maximum
    assert range_limits(0.05, float("nan"), AmclParams(laser_max_range=-1.0)) == (0.05, float("inf"))


def test_beam_pz_floor_on_the_exponent_keeps_every_bit():
    # exponents below -512 take libm's slow path; the floor at -500 must not change pz
    from tagloc_cli.mcl import laser_beam

    m, _, scan = _setup(n=50, seed=5)
    rng = np.random.default_rng(1)
    for kw in ({}, {"z_short": 0.0}, {"z_rand": 1e-150, "z_max": 1e-150}, {"z_hit": 1.0}):
        params = AmclParams.from_mapping({"laser_model_type": "beam", "max_beams": 60, **kw})
        model = BeamModel(params, m)
        model.exact = True  # numpy's exp, as the plain formula below
        prep = prepare_scan(scan, params, "floor")
        obs = prep.ranges_m[np.isfinite(prep.ranges_m)]
        # |z| up to 12 m: exponents from 0 to -3600, through libm's special-case range
        expected = np.abs(obs[None, :] + rng.uniform(-12.0, 12.0, (200, obs.size)))
        expected[:, 0] = obs[0] + np.linspace(6.0, 7.0, 200)  # z^2 / 2 sigma^2 in [450, 613]
        _, const = model._beam_terms(obs, prep.range_max_m)
        assert laser_beam._exp_floor(params.z_hit, const) == laser_beam._EXP_FLOOR
        sums = model._pz_cubed_sums(obs, prep.range_max_m)
        np.testing.assert_array_equal(sums(expected), model.pz_cubed(obs, expected,
                                                                     prep.range_max_m).sum(axis=1))
        pz, _, _ = model._pz_pass(obs, prep.range_max_m)(expected)
        z = obs[None, :] - expected
        plain = (params.z_hit * np.exp(z * z * (-1.0 / (2.0 * params.sigma_hit**2)))
                 + (z < 0.0) * model._beam_terms(obs, prep.range_max_m)[0][None, :]
                 + const[None, :])
        np.testing.assert_array_equal(pz.reshape(plain.shape), plain)


def test_beam_pz_has_no_exponent_floor_without_a_positive_constant_term():
    from tagloc_cli.mcl import laser_beam

    assert laser_beam._exp_floor(0.5, np.array([0.05, 0.0])) is None  # z_rand = 0, a reading < max
    assert laser_beam._exp_floor(0.5, np.array([1e-200])) is None  # too small to absorb exp(-500)
    assert laser_beam._exp_floor(0.5, np.array([1e-150])) == laser_beam._EXP_FLOOR


def test_cube_is_numpys_product_bit_for_bit():
    from tagloc_cli.mcl.laser_beam import cube

    rng = np.random.default_rng(9)
    x = np.concatenate([rng.random(7000) * 3.0, rng.random(3000) * 1e-100,
                        [0.0, 1.0, 2.0, 1e102, 1e-110, 5e-324]])
    buf = np.full(x.size + 2, -1.0)
    view = buf[1:-1]
    assert cube(x, view) is view
    with np.errstate(over="ignore", under="ignore"):
        want = x * x * x
    np.testing.assert_array_equal(view.view(np.int64), want.view(np.int64))
    assert buf[0] == -1.0 and buf[-1] == -1.0
    assert cube(x[:0], np.empty(0)).size == 0
