"""The filter's fast paths against the plain numpy references they replace.

The float32 likelihood-field kernel against the float64 end points (the same cells except within
float32 rounding of a cell border, the off-map ring on both sides); wrap_angle's fmod form
against np.mod's; the dense-grid cluster graph against the sorted one; the max/min convergence test
against the plain one; the pairwise-sum moments against a float64 reference.
"""

import math

import numpy as np
import pytest

from tagloc_cli.geometry import wrap_angle
from tagloc_cli.maps import OccupancyMap
from tagloc_cli.mcl import field_sum, kld
from tagloc_cli.mcl.cluster import _bin_graph, _chained, _sorted_bin_graph, cluster_labels
from tagloc_cli.mcl.field_sum import FieldSum
from tagloc_cli.mcl.kld import bin_columns, bin_indices, pack_bins
from tagloc_cli.mcl.laser import LaserObservation, LikelihoodFieldModel, prepare_scan, set_converged
from tagloc_cli.mcl.params import AmclParams


def _map(rows=37, cols=53, yaw=0.0):
    g = np.zeros((rows, cols), dtype=np.int8)
    g[0, :] = g[-1, :] = g[:, 0] = g[:, -1] = 100
    g[10:14, 20:25] = 100
    return OccupancyMap(grid=g, resolution_m=0.1, origin=np.array([-1.3, 0.7, yaw]))


def _flat_reference(rows, cols, origin_cells, yaw, r_cells, bearings):
    """Padded flat cell index of every end point, (B, N), in float64 with clipping."""
    ang = yaw[None, :] + bearings[:, None]
    x = origin_cells[None, :, 0] + 1.0 + r_cells[:, None] * np.cos(ang)
    y = origin_cells[None, :, 1] + 1.0 + r_cells[:, None] * np.sin(ang)
    ix = np.floor(np.clip(x, 0.0, cols + 1.0)).astype(np.int64)
    iy = np.floor(np.clip(y, 0.0, rows + 1.0)).astype(np.int64)
    return iy * (cols + 2) + ix, x, y


@pytest.mark.parametrize("chunk", [7, 32768])
def test_field_sum_reads_the_cells_of_the_float64_end_points(monkeypatch, chunk):
    monkeypatch.setattr(field_sum, "CHUNK_RAYS", chunk)  # several chunks, and a partial one
    rows, cols = 37, 53
    rng = np.random.default_rng(4)
    n = 300
    # origins on, near and far off the map (both sides), ranges up to far beyond it
    origin = np.column_stack([rng.uniform(-80, cols + 80, n), rng.uniform(-80, rows + 80, n)])
    origin[:100] = np.column_stack([rng.uniform(0, cols, 100), rng.uniform(0, rows, 100)])
    yaw = rng.uniform(-4, 4, n)
    r = rng.uniform(0, 40, 23)
    r[0] = 1e12  # clamped, still off the map
    b = rng.uniform(-math.pi, math.pi, 23)
    want, x, y = _flat_reference(rows, cols, origin, yaw, r, b)
    # one distinct, exactly representable value per map cell (its flat index) and -1 on the
    # whole padding ring (the off-map value): the sum over one beam reads the cell back
    table = np.arange((rows + 2) * (cols + 2), dtype=np.float32).reshape(rows + 2, cols + 2)
    table[0, :] = table[-1, :] = table[:, 0] = table[:, -1] = -1.0
    table = table.ravel()
    fs = FieldSum(rows, cols)
    got = np.stack([fs(table, origin, yaw, r[j:j + 1], b[j:j + 1]) for j in range(r.size)])
    # end points within float32 rounding of a cell border may fall either side
    near_border = (np.abs(x - np.round(x)) < 1e-3) | (np.abs(y - np.round(y)) < 1e-3)
    assert near_border.mean() < 0.01
    np.testing.assert_array_equal(got[~near_border], table[want[~near_border]])
    off = table[want] == -1.0
    assert off.mean() > 0.3 and (~off).mean() > 0.15  # both kinds were exercised
    # all beams at once: the float32 sum of the same cells
    ones = np.ones_like(table)
    np.testing.assert_array_equal(fs(ones, origin, yaw, r, b), np.full(n, r.size, np.float32))


def test_field_sum_of_no_particles_or_beams():
    fs = FieldSum(3, 4)
    table = np.ones(5 * 6, dtype=np.float32)
    assert fs(table, np.zeros((0, 2)), np.zeros(0), np.ones(2), np.zeros(2)).shape == (0,)
    np.testing.assert_array_equal(fs(table, np.ones((2, 2)), np.zeros(2), np.zeros(0), np.zeros(0)),
                                  [0.0, 0.0])


@pytest.mark.parametrize("map_yaw", [0.0, 0.3])
def test_likelihood_field_fast_path_matches_the_exact_one(map_yaw):
    m = _map(yaw=map_yaw)
    params = AmclParams.from_mapping({"laser_model_type": "likelihood_field", "max_beams": 40})
    rng = np.random.default_rng(2)
    poses = np.column_stack([rng.uniform(-1.5, 4.5, 500), rng.uniform(0.5, 4.6, 500),
                             rng.uniform(-math.pi, math.pi, 500)])
    angles = np.linspace(-2.0, 2.0, 121)
    ranges = rng.uniform(0.1, 4.0, angles.size)
    ranges[3] = np.nan
    scan = LaserObservation(ranges, angles, laser_pose_in_base=np.array([0.2, -0.05, 0.1]),
                            range_min_m=0.05, range_max_m=5.0)
    fast = LikelihoodFieldModel(params, m)
    exact = LikelihoodFieldModel(params, m)
    exact.exact = True
    got, want = fast.log_likelihood(poses, scan), exact.log_likelihood(poses, scan)
    assert got is not None and want is not None
    close = np.isclose(got, want, rtol=2e-6, atol=0.0)
    # a particle differs only where one of its end points sits on a cell border (float32)
    assert close.mean() > 0.97
    np.testing.assert_allclose(got, want, rtol=0.05)
    assert prepare_scan(scan, params).ranges_m.size > 30  # many beams per particle


@pytest.mark.parametrize("wide", [False, True])  # within +-3 pi (no fmod), and beyond
def test_wrap_angle_equals_the_np_mod_formula_bit_for_bit(wide):
    rng = np.random.default_rng(0)
    edges = [math.pi, -math.pi, 0.0, -0.0, 2 * math.pi, -2 * math.pi, 1e-300, -1e-300,
             math.nextafter(math.pi, 4), math.nextafter(-math.pi, -4),
             math.nextafter(3 * math.pi, 0), -math.nextafter(3 * math.pi, 0),
             math.nextafter(-math.pi, 0), 3 * math.pi - 2 * math.pi]
    a = np.concatenate([rng.uniform(-3 * math.pi, 3 * math.pi, 20000) * 0.999999,
                        rng.normal(0, 1, 2000), edges])
    if wide:
        a = np.concatenate([a, rng.uniform(-1e6, 1e6, 2000), [3 * math.pi, -3 * math.pi],
                            [np.inf, -np.inf, np.nan]])
    with np.errstate(invalid="ignore"):  # inf and NaN: NaN, as np.mod
        ref = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
        ref = np.where(ref <= -np.pi, ref + 2.0 * np.pi, ref)
        got = wrap_angle(a)
    np.testing.assert_array_equal(got.view(np.int64), ref.view(np.int64))
    for i in range(0, a.size, 97):  # one by one too (0-d arrays)
        assert wrap_angle(a[i]).view(np.int64) == ref[i].view(np.int64) or a[i] != a[i]
    assert float(wrap_angle(-math.pi)) == math.pi and wrap_angle(1.0).shape == ()
    assert np.all((got[np.isfinite(got)] > -math.pi) & (got[np.isfinite(got)] <= math.pi))


def test_wrap_angle_skips_only_empty_masked_passes():
    """The fast path skips a masked pass when the input's extremes prove its mask empty: every
    combination (none, the >= 2 pi one, the < 0 one, both; the last fix-up at -pi or not) must
    give the np.mod formula's bits."""
    rng = np.random.default_rng(4)
    tiny = math.nextafter(-math.pi, 0.0) - (-math.pi)
    groups = [rng.uniform(-0.5, 0.5, 3000),  # small increments: no masked pass at all
              rng.uniform(-math.pi + 1e-9, math.pi - 1e-9, 3000),
              rng.uniform(0.5, 2.9 * math.pi, 3000),  # only the >= 2 pi pass
              rng.uniform(-2.9 * math.pi, -0.5, 3000),  # only the < 0 pass
              np.array([-math.pi, -math.pi + tiny, 0.1]),  # -pi: only the last fix-up
              np.array([-math.pi + tiny, 0.2]), np.array([math.pi, 0.0, -0.0]),
              np.array([2.0 * math.pi - 1e-12, 3.0]), np.array([-0.0]), np.zeros(0)]
    for a in groups:
        ref = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
        ref = np.where(ref <= -np.pi, ref + 2.0 * np.pi, ref)
        got = wrap_angle(a)
        np.testing.assert_array_equal(got.view(np.int64), ref.view(np.int64))
        got[...] = 7.0  # a fresh array, never the input
        assert not np.any(a == 7.0)


def test_dense_bin_graph_equals_the_sorted_one():
    rng = np.random.default_rng(1)
    for n, spread in ((1, 1.0), (50, 0.2), (3000, 1.0), (3000, 500.0)):  # the last: sort path
        p = rng.normal(3.0, spread, (n, 3))
        p[:, 2] = rng.uniform(-4, 4, n)
        cols = bin_columns(p, 0.5, math.radians(10))
        k, inv, src, dst = _bin_graph(*cols, 36)
        k2, inv2, src2, dst2 = _sorted_bin_graph(*cols, 36)
        inv, inv2 = inv(), inv2()  # (computed on demand)
        assert k == k2
        # the caller's box (cluster_labels' extremes) gives the same graph
        box = int(cols[0].min()), int(cols[0].max()), int(cols[1].min()), int(cols[1].max())
        k3, inv3, src3, dst3 = _bin_graph(*cols, 36, box)
        for got, want in zip((k3, inv3(), src3, dst3), (k, inv, src, dst), strict=True):
            np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(inv, inv2)
        np.testing.assert_array_equal(src, src2)
        np.testing.assert_array_equal(dst, dst2)
        # the bins are numbered as np.unique orders the packed keys
        _, i3 = np.unique(pack_bins(bin_indices(p, 0.5, math.radians(10))), return_inverse=True)
        np.testing.assert_array_equal(inv, i3.reshape(-1))


def _edges(k, pairs):
    src = np.array([a for a, b in pairs] + [b for a, b in pairs], dtype=np.int64)
    dst = np.array([b for a, b in pairs] + [a for a, b in pairs], dtype=np.int64)
    return k, src, dst


def test_chained_is_a_sufficient_test_for_one_cluster():
    assert _chained(*_edges(3, [(0, 1), (1, 2)]))  # a path: each bin touches a lower one
    assert _chained(*_edges(3, [(0, 2), (1, 2)]))  # bin 1's only neighbour is higher: the last
    assert not _chained(*_edges(4, [(0, 1), (2, 3)]))  # two clusters
    assert not _chained(*_edges(3, [(0, 1)]))  # bin 2 alone
    # one cluster that neither direction chains (1 only above, 2 only below): says nothing
    assert not _chained(*_edges(4, [(0, 3), (1, 3), (0, 2)]))
    # a real blob the test decides, and two blobs it must not call one cluster
    rng = np.random.default_rng(3)
    blob = np.column_stack([rng.normal(0, 0.5, 400), rng.normal(0, 0.3, 400),
                            rng.normal(0, 0.08, 400)])
    cols = bin_columns(blob, 0.5, math.radians(10))
    k, _, src, dst = _bin_graph(*cols, 36)
    assert k > 8 and _chained(k, src, dst)
    assert cluster_labels(blob, 0.5, math.radians(10))[1] == 1
    two = np.vstack([blob, blob + np.array([6.0, 0.0, 0.0])])
    cols = bin_columns(two, 0.5, math.radians(10))
    k, _, src, dst = _bin_graph(*cols, 36)
    assert not _chained(k, src, dst)
    labels, n = cluster_labels(two, 0.5, math.radians(10))
    assert n == 2 and len(set(labels[:400])) == 1 and len(set(labels[400:])) == 1


def test_clusters_of_two_separate_clouds_and_one_across_the_yaw_seam(monkeypatch):
    rng = np.random.default_rng(5)
    a = np.column_stack([rng.normal(0, 0.1, 200), rng.normal(0, 0.1, 200), rng.normal(0, 0.05, 200)])
    b = a + np.array([5.0, 0.0, 0.0])
    seam = a + np.array([0.0, 3.0, 0.0])
    seam[:, 2] = wrap_angle(math.pi + rng.normal(0, 0.05, 200))  # both ends of the yaw bins
    poses = np.vstack([a, b, seam])
    labels, k = cluster_labels(poses, 0.5, math.radians(10))
    assert k == 3
    assert [len(set(labels[i:i + 200])) for i in (0, 200, 400)] == [1, 1, 1]
    # the same labels (numbers included) as through np.unique's sort
    monkeypatch.setattr(kld, "DENSE_CELLS_MIN", 0)
    monkeypatch.setattr(kld, "DENSE_CELLS_PER_PARTICLE", 0)
    sorted_labels, sorted_k = cluster_labels(poses, 0.5, math.radians(10))
    assert sorted_k == k
    np.testing.assert_array_equal(sorted_labels, labels)


def test_set_converged_equals_the_plain_test():
    rng = np.random.default_rng(3)
    for t in range(400):
        n = int(rng.integers(1, 200))
        p = rng.normal(rng.normal(0, 50), rng.uniform(0.01, 0.5), (n, 3))
        dev = float(np.abs(p[:, :2] - p[:, :2].mean(axis=0)).max())
        d = dev if t % 2 else dev * (1 - 1e-15)  # exactly at, and just inside, the bound
        if t % 9 == 0:
            p[-1, 1] = np.nan
        want = bool(np.all(np.abs(p[:, :2] - p[:, :2].mean(axis=0)) <= d))
        assert set_converged(p, d) == want
    assert not set_converged(np.zeros((0, 3)), 1.0)


def test_moments_match_a_plain_weighted_reference():
    from tagloc_cli.mcl.filter import _moments

    rng = np.random.default_rng(8)
    p = rng.normal([2.0, -1.0, 3.0], [0.4, 0.2, 0.3], (20000, 3))
    p[:, 2] = wrap_angle(p[:, 2])
    w = rng.random(20000)
    x, y, yaw = np.ascontiguousarray(p.T)
    mean, cov = _moments(np.vstack([x, y, np.cos(yaw), np.sin(yaw)]), w)
    wn = w / w.sum()
    mx, my = np.dot(wn, x), np.dot(wn, y)
    c, s = np.dot(wn, np.cos(yaw)), np.dot(wn, np.sin(yaw))
    np.testing.assert_allclose(mean, [mx, my, math.atan2(s, c)], rtol=0, atol=1e-12)
    np.testing.assert_allclose(cov[:2, :2], np.cov(np.vstack([x, y]), aweights=w, bias=True),
                               rtol=1e-9)
    assert cov[2, 2] == pytest.approx(-2.0 * math.log(math.hypot(c, s)), rel=1e-9)


def test_cone_skip_tables_equal_the_reference_sweep() -> None:
    """The ray caster's cone tables (major-first int16 sweep) hold exactly the reference's values
    on padded grids (the last minor row non-free, as the caster's crop)."""
    from tagloc_cli.mcl.raycast_tables import _box_major, _cone_major, _cone_reference, _row_run, _run_major

    rng = np.random.default_rng(7)
    for h, w, p in ((40, 70, 0.1), (97, 31, 0.03), (3, 300, 0.3), (2, 5, 0.5), (6, 1, 0.4),
                    (30, 600, 0.002)):
        nonfree = rng.random((h, w)) < p
        nonfree[-1] = True
        run = _row_run(nonfree)
        run_t = _run_major(np.ascontiguousarray(nonfree.T))
        assert np.array_equal(run_t, run.T), (h, w)
        box = _box_major(np.ascontiguousarray(nonfree.T))
        for q in (1, 2, 4, 8, 16, 64, 256):
            out = np.empty((w, h), dtype=np.uint8)
            _cone_major(box, q, out)
            assert np.array_equal(out, _cone_reference(nonfree, run, q).T), (h, w, q)


def test_major_run_of_a_grid_too_long_for_int16_indices_equals_the_reference(monkeypatch) -> None:
    """A major axis of 32256 cells or more takes int32 indices, one cell shorter int16: the runs
    equal the reference's on either side, the last cells capped and the far end free. The bound
    the docstring gives for int16 (major - 1 + _CAP <= 32767) is exact: forced int16, the runs
    are right at that length and wrong one cell longer."""
    from tagloc_cli.mcl import raycast_tables
    from tagloc_cli.mcl.raycast_tables import _CAP, _index_dtype, _row_run, _run_major

    rng = np.random.default_rng(17)

    def grid(w):
        nonfree = rng.random((2, w)) < 0.004
        nonfree[0, w - 3] = True
        return nonfree

    for w in (2**15 - 2 * _CAP - 3, 2**15 - 2 * _CAP - 2, 33000):
        assert _index_dtype(w) == (np.int16 if w < 2**15 - 2 * _CAP - 2 else np.int32), w
        nonfree = grid(w)
        run_t = _run_major(np.ascontiguousarray(nonfree.T))
        assert run_t.dtype == np.int16
        assert np.array_equal(run_t, _row_run(nonfree).T), w
        assert run_t[w - 4, 0] == 1 and run_t[-1, 0] == _CAP
    monkeypatch.setattr(raycast_tables, "_index_dtype", lambda major: np.int16)
    for w, right in ((2**15 - _CAP, True), (2**15 - _CAP + 1, False)):
        nonfree = grid(w)
        assert np.array_equal(_run_major(np.ascontiguousarray(nonfree.T)), _row_run(nonfree).T) is right, w


def test_cone_sweep_of_stacked_tables_equals_one_table_at_a_time() -> None:
    """Several tables of one shape swept together ((major, k, minor), into a strided view, as the
    caster builds the four orientations of one major length) give each table's own sweep."""
    from tagloc_cli.mcl.raycast_tables import _box_major, _cone_major

    rng = np.random.default_rng(11)
    for w, h in ((70, 40), (5, 2), (301, 3)):
        grids = [rng.random((w, h)) < p for p in (0.02, 0.1, 0.4)]  # [major][minor]
        for g in grids:
            g[:, -1] = True  # padded: the last minor column non-free
        boxes = [_box_major(g) for g in grids]
        stacked = np.stack(boxes, axis=1)
        for q in (1, 2, 4, 8, 16, 64, 256):
            table = np.zeros((3, w, h), dtype=np.uint8)
            _cone_major(stacked, q, table.transpose(1, 0, 2))
            for j, box in enumerate(boxes):
                one = np.empty((w, h), dtype=np.uint8)
                _cone_major(box, q, one)
                assert np.array_equal(table[j], one), (w, h, q, j)


def test_flat_row_sweep_of_padded_tables_equals_the_reference_and_needs_the_padding() -> None:
    """Tables whose last minor column is non-free (the caster's padded grids), stacked or alone,
    each equal the int64 reference; a table without that column is refused, not swept wrong."""
    from tagloc_cli.mcl.raycast_tables import _box_major, _cone_major, _cone_reference, _row_run

    rng = np.random.default_rng(13)
    for w, h in ((70, 40), (9, 2), (260, 5)):
        grids = []
        for p in (0.02, 0.1, 0.4):
            nonfree = rng.random((h, w)) < p  # [minor][major], as _cone_reference takes it
            nonfree[-1] = True  # the last minor row non-free; every other border stays random
            grids.append(nonfree)
        boxes = [_box_major(np.ascontiguousarray(g.T)) for g in grids]
        for q in (1, 2, 4, 8, 16, 64, 256):
            table = np.zeros((3, w, h), dtype=np.uint8)
            _cone_major(np.stack(boxes, axis=1), q, table.transpose(1, 0, 2))
            for j, g in enumerate(grids):
                want = _cone_reference(g, _row_run(g), q).T
                assert np.array_equal(table[j], want), (w, h, q, j)
                one = np.empty((w, h), dtype=np.uint8)
                _cone_major(boxes[j], q, one)
                assert np.array_equal(one, want), (w, h, q, j)
        # one free cell in one table's last minor column: the stacked sweep and that table's own
        g = grids[1].copy()
        g[-1, w // 2] = False
        bad = _box_major(np.ascontiguousarray(g.T))
        for q in (1, 256):
            with pytest.raises(ValueError, match="last minor column must be non-free"):
                _cone_major(np.stack([boxes[0], bad], axis=1), q, np.empty((w, 2, h), np.uint8))
            with pytest.raises(ValueError, match="last minor column must be non-free"):
                _cone_major(bad, q, np.empty((w, h), np.uint8))


def test_raycaster_table_is_each_orientations_cone_sweep() -> None:
    """RangeCaster's table, orientation by orientation and cone by cone, is the one-table sweep of
    that orientation's flipped / transposed grid (the layout the rays index)."""
    from tagloc_cli.maps import OccupancyMap
    from tagloc_cli.mcl.raycast import RangeCaster
    from tagloc_cli.mcl.raycast_tables import _box_major, _cone_major

    rng = np.random.default_rng(5)
    # wide and tall: the groups' shared sweep buffer then serves a smaller group after a larger
    for shape in ((23, 41), (41, 23)):
        grid = np.where(rng.random(shape) < 0.15, 100, 0).astype(np.int8)
        grid[0, :] = -1
        caster = RangeCaster(OccupancyMap(grid=grid, resolution_m=0.1, origin=(0.0, 0.0, 0.0)))
        _check_cone_planes(caster, _box_major, _cone_major)


def _check_cone_planes(caster, _box_major, _cone_major):
    nonfree = caster._nonfree_flat.reshape(caster._hp, caster._wp)
    planes = caster._table.reshape(8, len(caster.cone_qs), -1)
    for code in range(8):
        v = nonfree
        if code & 2:
            v = v[:, ::-1]
        if code & 1:
            v = v[::-1, :]
        if code & 4:
            v = v.T
        v_t = np.ascontiguousarray(v.T)
        assert caster._major_stride[code] == v_t.shape[1]
        assert caster._offsets[code] == code * planes.shape[1] * planes.shape[2]
        for i, q in enumerate(caster.cone_qs):
            want = np.empty(v_t.shape, dtype=np.uint8)
            _cone_major(_box_major(v_t), q, want)
            assert np.array_equal(planes[code, i].reshape(v_t.shape), want), (code, q)


def _moments_reference(x, y, w, cos_yaw, sin_yaw):
    """The moments as five 1-D pairwise sums each (the form the (4, N) block replaced)."""
    wn = w / float(w.sum())
    mx, my = float((wn * x).sum()), float((wn * y).sum())
    c, s = float((wn * cos_yaw).sum()), float((wn * sin_yaw).sum())
    dx, dy = x - mx, y - my
    wdx = wn * dx
    cov = [float((wdx * dx).sum()), float((wdx * dy).sum()), float(((wn * dy) * dy).sum())]
    return np.array([mx, my, math.atan2(s, c)]), cov


@pytest.mark.parametrize("n", [1, 9, 130, 2000, 8193, 40001])
def test_moments_block_equals_the_one_dimensional_sums_bit_for_bit(n):
    from tagloc_cli.mcl.filter import _moments

    rng = np.random.default_rng(n)
    x, y, yaw = rng.normal(3.0, 0.5, n), rng.normal(-2.0, 0.3, n), rng.uniform(-3, 3, n)
    w = rng.random(n)
    xycs = np.vstack([x, y, np.cos(yaw), np.sin(yaw)])
    mean, cov = _moments(xycs, w)
    want_mean, want_cov = _moments_reference(x, y, w, np.cos(yaw), np.sin(yaw))
    assert mean.tobytes() == want_mean.tobytes()
    assert [cov[0, 0], cov[0, 1], cov[1, 1]] == want_cov and cov[1, 0] == cov[0, 1]
    # an F-ordered block (what xycs[:, mask] gives) is made C-contiguous first: the same bits
    assert _moments(np.asfortranarray(xycs), w)[0].tobytes() == want_mean.tobytes()


@pytest.mark.parametrize("n", [1, 3, 1000, 65537])
def test_exp_of_a_constant_array_is_the_exp_of_its_value(n):
    """The filter fills exp(log w) and n_eff's terms of uniform weights from one exp."""
    for v in (-math.log(n), 2.0 * -math.log(n), -7.123456789):
        assert np.exp(np.full(n, v)).tobytes() == np.full(n, np.exp(np.array([v]))[0]).tobytes()


def test_cached_weights_and_n_eff_equal_fresh_ones():
    from tagloc_cli.mcl.filter import ParticleFilter

    params = AmclParams.from_mapping({"min_particles": 100, "max_particles": 3000})
    f = ParticleFilter(params, np.random.default_rng(5))
    f.init_gaussian([1.0, 2.0, 0.3], np.diag([0.5, 0.5, 0.2]))
    for step in range(4):
        for _ in range(2):  # a second read comes from the cache
            assert f.weights.tobytes() == np.exp(f.log_weights).tobytes()
            assert f.n_eff == float(1.0 / np.sum(np.exp(2.0 * f.log_weights)))
        w = f.weights
        w[:] = 0.0  # a caller's copy: the filter's own weights are not touched
        assert f.weights.sum() > 0.0
        f.update(-np.square(f.poses[:, 0] - 1.0 - 0.1 * step))
        f.resample()


def test_kld_keep_equals_kld_cut_of_the_packed_keys():
    from tagloc_cli.mcl.kld import bin_keys, kld_cut, kld_keep

    rng = np.random.default_rng(12)
    for trial in range(60):
        m = int(rng.integers(1, 4000))
        spread = float(rng.choice([0.05, 0.4, 2.0, 300.0]))  # the last: the sorted fallback
        p = rng.normal(rng.normal(0, 20, 3), spread, (m, 3))
        bxy, byaw = float(rng.choice([0.25, 0.5])), float(rng.choice([math.radians(10), 0.7]))
        lo, hi = int(rng.integers(1, 500)), int(rng.integers(500, 5000))
        err, z = float(rng.choice([0.01, 0.05])), float(rng.choice([0.99, 3.0]))
        want = kld_cut(bin_keys(p, bxy, byaw), err, z, lo, hi)
        assert kld_keep(p, bxy, byaw, err, z, lo, hi) == want, trial
        yaw = wrap_angle(p[:, 2])
        before = yaw.copy()
        assert kld_keep(p, bxy, byaw, err, z, lo, hi, cols=bin_columns(p, bxy, byaw, yaw)) == want, trial
        assert yaw.tobytes() == before.tobytes()  # the caller's yaw is read, not changed
    assert kld_keep(np.zeros((0, 3)), 0.5, 0.2, 0.01, 0.99, 10, 100) == 0
    # the cached limit table: kld_limit's values (elementwise: a longer table agrees), read-only
    from tagloc_cli.mcl.kld import _limit_table, kld_limit
    for size in (1, 7, 3000):
        t = _limit_table(size, 0.05, 0.99, 500, 2000)
        np.testing.assert_array_equal(t, kld_limit(np.arange(size), 0.05, 0.99, 500, 2000))
        assert not t.flags.writeable
    assert _limit_table(3000, 0.05, 0.99, 500, 2000)[:7].tolist() == _limit_table(7, 0.05, 0.99,
                                                                                  500, 2000).tolist()


def test_field_sum_rows_form_equals_the_origin_form():
    rows, cols = 37, 53
    rng = np.random.default_rng(9)
    n = 700
    origin = np.column_stack([rng.uniform(-5, cols + 5, n), rng.uniform(-5, rows + 5, n)])
    yaw = rng.uniform(-4, 4, n)
    r, b = rng.uniform(0, 40, 31), rng.uniform(-math.pi, math.pi, 31)
    table = rng.random((rows + 2) * (cols + 2)).astype(np.float32)
    fs = FieldSum(rows, cols)
    want = fs(table, origin, yaw, r, b)
    q = np.vstack([np.cos(yaw), np.sin(yaw), (origin + 1.0).T]).astype(np.float32)
    assert fs.sum_q(table, q, r, b).tobytes() == want.tobytes()


@pytest.mark.parametrize("kind", ["likelihood_field_prob", "likelihood_field_tempered"])
@pytest.mark.parametrize("map_yaw", [0.0, 0.3])
def test_product_likelihood_fields_fast_path_matches_the_exact_one(kind, map_yaw):
    from tagloc_cli.mcl.laser_models import make_laser_model

    m = _map(yaw=map_yaw)
    params = AmclParams.from_mapping({"laser_model_type": kind, "max_beams": 40,
                                      "do_beamskip": True, "beam_skip_threshold": 0.5})
    from tagloc_cli.mcl.laser import laser_origins
    from tagloc_cli.mcl.raycast import RangeCaster

    rng = np.random.default_rng(3)
    angles = np.linspace(-2.0, 2.0, 121)
    mount = np.array([0.15, 0.05, -0.1])
    truth = np.array([[2.6, 2.2, 0.4]])
    # (+ map_yaw: on the rotated map the scan fits the cloud only in part; beams to skip too)
    ranges = RangeCaster(m).cast(laser_origins(truth, mount[:2]), truth[:, 2] + mount[2] + map_yaw,
                                 angles, 5.0)[0]
    ranges[60:66] = 0.35  # a person in front of the laser: beams most particles disagree with
    ranges[5] = np.nan
    scan = LaserObservation(ranges, angles, laser_pose_in_base=mount, range_min_m=0.05,
                            range_max_m=5.0)
    fast, exact = make_laser_model(params, m), make_laser_model(params, m)
    exact.exact = True
    for converged in (False, True):  # True: beam skipping's mask, the same on both paths
        spread = [0.05, 0.05, 0.02] if converged else [1.0, 1.0, 2.0]
        poses = truth + rng.normal(0.0, spread, (400, 3))
        got = fast.log_likelihood(poses, scan, converged=converged)
        want = exact.log_likelihood(poses, scan, converged=converged)
        assert got is not None and want is not None and got.dtype == np.float64
        np.testing.assert_array_equal(fast.last_beam_mask, exact.last_beam_mask)
        assert converged == (not fast.last_beam_mask.all())  # skipping did skip beams
        # float32 log table and sum: a few 1e-5 nats; a particle with an end point on a cell
        # border reads the neighbouring cell's value
        close = np.isclose(got, want, rtol=0.0, atol=2e-4)
        assert close.mean() > 0.9
        np.testing.assert_allclose(got, want, rtol=0.1)
        assert np.abs(got - want).max() > 0.0  # the float32 path ran


def test_cluster_numbers_follow_the_smallest_bin_of_each_cluster():
    """Hooking's roots are each component's smallest bin, as min-label propagation's were: the
    clusters are numbered in the order of their smallest (x, y, yaw) bin, on wide clouds of many
    clusters too (both graph paths)."""
    rng = np.random.default_rng(21)
    for trial in range(12):
        n = int(rng.integers(50, 1500))
        p = rng.normal(0.0, [3.0, 3.0, 1.0], (n, 3))
        p[:, 2] = wrap_angle(p[:, 2])
        bins = bin_indices(p, 0.5, math.radians(10))
        labels, k = cluster_labels(p, 0.5, math.radians(10))
        assert k > 5, trial
        # the smallest bin of each cluster, in cluster order, is increasing (packed-key order)
        keys = pack_bins(bins)
        smallest = [keys[labels == c].min() for c in range(k)]
        assert smallest == sorted(smallest), trial
        # and bins touching (26-neighbourhood, yaw wrapped) share a cluster
        order = np.argsort(keys)
        for i in order[:50]:
            d = np.abs(bins - bins[i])
            d[:, 2] = np.minimum(d[:, 2], 36 - d[:, 2])
            touching = np.flatnonzero((d <= 1).all(axis=1))
            assert (labels[touching] == labels[i]).all(), trial


@pytest.mark.parametrize("model_type", ["likelihood_field", "likelihood_field_prob", "likelihood_field_tempered"])
def test_likelihood_fields_leave_the_callers_poses_alone(model_type: str) -> None:
    """One particle (a (1, 3) array is C- and F-contiguous) and F-ordered poses: the kernel shifts
    its own copy of x and y, never the filter's poses."""
    from tagloc_cli.mcl import AmclParams, LaserObservation
    from tagloc_cli.mcl.laser_models import make_laser_model

    grid = np.zeros((40, 40), dtype=np.int8)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = 100
    occ = OccupancyMap(grid, 0.05, np.array([-1.0, -1.0, 0.0]))
    model = make_laser_model(AmclParams(laser_model_type=model_type, max_beams=30), occ)
    scan = LaserObservation.from_scan(np.full(90, 0.6), -math.pi, 2 * math.pi / 90, 0.05, 5.0)
    for poses in (np.array([[0.3, 0.0, 0.2]]), np.asfortranarray([[0.3, 0.0, 0.2], [0.1, 0.2, -1.0]])):
        before = poses.copy()
        ll = model.log_likelihood(poses, scan)
        assert ll is not None and np.isfinite(ll).all()
        assert np.array_equal(poses, before)


def test_a_nan_particle_does_not_pass_for_one_cluster():
    # A NaN pose's bin is the most negative int64: max - min of its column wraps round. The
    # one-cluster shortcut must not take such a cloud for a converged one (the estimate would
    # then average every particle, NaN included, instead of the heaviest cluster).
    poses = np.array([[0.0, 0.0, -3.1], [10.0, 10.0, -3.1], [np.nan, np.nan, np.nan]])
    with np.errstate(invalid="ignore"):  # NaN cast to a bin
        labels, k = cluster_labels(poses, 0.5, math.radians(10))
    assert k == 3 and len(set(labels.tolist())) == 3
    # the two finite particles alone are two clusters, and one particle is one
    assert cluster_labels(poses[:2], 0.5, math.radians(10))[1] == 2
    assert cluster_labels(poses[:1], 0.5, math.radians(10))[1] == 1


def test_hypot_of_integers_is_numpys_formula_bit_for_bit():
    """The caster's ranges |(k, n(k))| by cv2.magnitude: the same bits as np.sqrt(k*k + n*n) for
    integer steps up to the step counter's 2^20 (and into a view, as the caster's out rows)."""
    from tagloc_cli.mcl.raycast import _MAX_STEPS, hypot_of_integers

    rng = np.random.default_rng(6)
    k = np.concatenate([rng.integers(0, 700, 5000), rng.integers(0, _MAX_STEPS, 5000),
                        [0, 1, _MAX_STEPS - 1, _MAX_STEPS - 1, 3]]).astype(np.float64)
    n = np.floor(k * rng.random(k.size))
    n[-5:] = [0, 0, _MAX_STEPS - 1, 0, 4]
    want = np.sqrt(k * k + n * n)
    buf = np.full(k.size + 3, -1.0)
    view = buf[2:-1]
    assert hypot_of_integers(k, n, view) is view
    np.testing.assert_array_equal(view.view(np.int64), want.view(np.int64))
    assert buf[:2].tolist() == [-1.0, -1.0] and buf[-1] == -1.0  # nothing written outside
    assert view[-1] == 5.0 and view[0 + k.size - 5] == 0.0
    assert hypot_of_integers(k[:0], n[:0], np.empty(0)).size == 0


def test_cast_reduce_chunks_are_equal_and_a_small_tail_is_merged(monkeypatch) -> None:
    """The setup chunks of ~_SETUP_CHUNK rays are equal, a last one under a quarter full joins
    the others, and the grouping changes no bit of any reducer's result: a plain sum, the beam
    model's pz^3 sums and beam_tempered's log sums (a fresh reducer per call, so no buffer of
    an earlier call is reused) equal the reducer on the whole cast and on 37-particle chunks."""
    from tagloc_cli.maps import OccupancyMap
    from tagloc_cli.mcl import AmclParams, raycast
    from tagloc_cli.mcl.laser_beam import BeamModel
    from tagloc_cli.mcl.laser_tempered import BeamTemperedModel
    from tagloc_cli.mcl.raycast import RangeCaster

    rng = np.random.default_rng(21)
    grid = np.where(rng.random((60, 90)) < 0.06, 100, 0).astype(np.int8)
    caster = RangeCaster(OccupancyMap(grid=grid, resolution_m=0.1, origin=(0.0, 0.0, 0.0)))
    bearings = np.linspace(-np.pi, np.pi, 60, endpoint=False)
    limit = np.full(60, 3.0)
    obs = rng.uniform(0.2, 6.0, 60)
    obs[:4] = 6.0  # max-range readings
    beam = BeamModel(AmclParams(laser_model_type="beam"), caster._map, caster)
    tempered = BeamTemperedModel(AmclParams(laser_model_type="beam_tempered"), caster._map, caster)
    reducers = {"sum": lambda: lambda r: r.sum(axis=1),
                "beam": lambda: beam._pz_cubed_sums(obs, 6.0),
                "beam_tempered": lambda: tempered._log_pz_sums(obs, 6.0)}
    free = np.argwhere(grid == 0)
    for n, want in ((611, [611]), (800, [400, 400]), (2000, [500] * 4), (546, [546]),
                    (683, [342, 341])):
        cells = free[rng.integers(0, free.shape[0], n)]  # (row, col): every particle casts
        xy = (cells[:, ::-1] + rng.uniform(0.0, 1.0, (n, 2))) * 0.1
        yaw = rng.uniform(-np.pi, np.pi, n)
        whole = caster.cast(xy, yaw, bearings, 6.0, limit)
        assert raycast._chunk_rows(n, 60) == want[0]
        got = {}
        for name, make in reducers.items():
            rows: list[int] = []

            def counted(r, rows=rows, reduce=make()):
                rows.append(r.shape[0])
                return reduce(r)

            got[name] = caster.cast_reduce(xy, yaw, bearings, 6.0, counted, limit)
            assert rows == want and max(rows) <= raycast._chunk_cap(60) == 546 + 136 + 1, (n, rows)
            assert np.array_equal(got[name], make()(whole)), (n, name)
        monkeypatch.setattr(raycast, "_SETUP_CHUNK", 60 * 37)  # chunks of 37 particles
        small = RangeCaster(OccupancyMap(grid=grid, resolution_m=0.1, origin=(0.0, 0.0, 0.0)))
        for name, make in reducers.items():
            assert np.array_equal(small.cast_reduce(xy, yaw, bearings, 6.0, make(), limit), got[name]), (n, name)
        monkeypatch.undo()
