"""tagloc's likelihood_field_tempered: the likelihood-field product raised to a tempering exponent
(effective beams, then adaptive for a minimum effective sample size)."""

import math

import numpy as np
import pytest

from tagloc_cli.maps import OccupancyMap
from tagloc_cli.mcl.laser import LaserObservation, LikelihoodFieldProbModel
from tagloc_cli.mcl.laser_models import make_laser_model
from tagloc_cli.mcl.laser_tempered import (
    LikelihoodFieldTemperedModel,
    adaptive_tempering,
    ess_fraction,
    tempering_factor,
)
from tagloc_cli.mcl.params import AmclParams
from tagloc_cli.mcl.raycast import RangeCaster


def box_room():
    """A 0.1 m grid: 4 m x 3 m room with a pillar (walls 100), unknown outside."""
    g = np.full((34, 44), -1, dtype=np.int8)
    g[2:32, 2:42] = 100
    g[3:31, 3:41] = 0
    g[12:16, 20:23] = 100
    return OccupancyMap(grid=g, resolution_m=0.1, origin=np.zeros(3))


def true_scan(m, truth, n_beams=181, noise=0.01, seed=0):
    angles = np.linspace(-math.pi, math.pi, n_beams, endpoint=False)
    ranges = RangeCaster(m).cast(truth[None, :2], truth[2:3], angles, 8.0)[0]
    ranges = ranges + np.random.default_rng(seed).normal(0, noise, ranges.size)
    return LaserObservation(ranges, angles, range_min_m=0.05, range_max_m=8.0)


def params(**kw):
    return AmclParams.from_mapping({"laser_model_type": "likelihood_field_tempered", **kw})


TRUTH = np.array([1.1, 0.9, 0.4])


def near_truth(pose):
    return math.hypot(*(pose[:2] - TRUTH[:2])) < 0.15 and abs(pose[2] - TRUTH[2]) < 0.1


def cloud(n=200, seed=1):
    rng = np.random.default_rng(seed)
    poses = TRUTH + rng.normal(0, [0.2, 0.2, 0.1], (n, 3))
    poses[0] = TRUTH
    return poses


def test_named_model_and_exact_product_without_tempering():
    m = box_room()
    scan = true_scan(m, TRUTH)
    poses = cloud()
    p = params(max_beams=40, tempered_effective_beams=40)
    model = make_laser_model(p, m)
    assert isinstance(model, LikelihoodFieldTemperedModel)
    nav2 = LikelihoodFieldProbModel(p, m).log_likelihood(poses, scan)
    np.testing.assert_array_equal(model.log_likelihood(poses, scan), nav2)


def test_tempered_equals_its_formula_on_a_hand_computed_case():
    # two beams straight along +x from (1.0, 1.55) in a room whose walls are 0.1 m cells
    m = box_room()
    pose = np.array([[1.0, 1.55, 0.0]])
    scan = LaserObservation(np.array([2.95, 2.5]), np.array([0.0, 0.0]), range_min_m=0.0,
                            range_max_m=8.0)
    p = params(max_beams=2, tempered_effective_beams=0.5, sigma_hit=0.2)
    # end points at x = 3.95 (cell 39, free, 0.2 m from the wall cells of column 41) and
    # x = 3.5 (cell 35, 0.6 m from the wall); distances between cell centres
    d = m.distance_field_m(2.0)
    d1, d2 = float(d[15, 39]), float(d[15, 35])
    assert d1 == pytest.approx(0.2, abs=1e-6) and d2 == pytest.approx(0.6, abs=1e-6)

    def pz(dd):
        return 0.5 * math.exp(-dd * dd / (2 * 0.2**2)) + 0.5 / 8.0

    want = 0.25 * (math.log(pz(d1)) + math.log(pz(d2)))  # kappa = 0.5 effective / 2 used
    got = make_laser_model(p, m).log_likelihood(pose, scan)
    assert got[0] == pytest.approx(want, rel=1e-6)


def test_tempering_flattens_the_weights_by_the_expected_factor():
    m = box_room()
    scan = true_scan(m, TRUTH)
    poses = cloud()
    full = make_laser_model(params(max_beams=60, tempered_effective_beams=60), m)
    tempered = make_laser_model(params(max_beams=60, tempered_effective_beams=6), m)
    ll_full = full.log_likelihood(poses, scan)
    ll_t = tempered.log_likelihood(poses, scan)
    used = int(np.count_nonzero(full.last_beam_mask))
    # log-weight differences shrink by exactly kappa = 6 / used
    np.testing.assert_allclose(ll_t - ll_t[0], (ll_full - ll_full[0]) * 6 / used, rtol=1e-12,
                               atol=1e-9)
    assert ess_fraction(ll_t) > 3 * ess_fraction(ll_full)
    # and the best particle is next to the true pose (the field is quantized to 0.1 m cells)
    assert near_truth(poses[np.argmax(ll_t)])


def test_more_beams_do_not_sharpen_the_weights():
    """A scan weighs as tempered_effective_beams independent beams: 180 beams give about the
    weights of 45, where the untempered product would be four times as sharp."""
    m = box_room()
    scan = true_scan(m, TRUTH, n_beams=360)
    poses = cloud()
    few = make_laser_model(params(max_beams=45, tempered_effective_beams=30), m)
    many = make_laser_model(params(max_beams=180, tempered_effective_beams=30), m)
    a, b = few.log_likelihood(poses, scan), many.log_likelihood(poses, scan)
    spread_a, spread_b = np.std(a), np.std(b)
    assert 0.75 < spread_b / spread_a < 1.33


def test_adaptive_tempering_keeps_the_minimum_effective_sample_size():
    rng = np.random.default_rng(3)
    ll = rng.normal(0, 40, 500)  # a very peaked update: one particle takes everything
    assert ess_fraction(ll) < 0.01
    k = adaptive_tempering(ll, 1.0, 0.5)
    assert 0 < k < 1
    assert ess_fraction(k * ll) == pytest.approx(0.5, abs=0.01)
    # never raised, never lowered when the update is already flat enough
    assert adaptive_tempering(ll * 1e-4, 1.0, 0.5) == 1.0
    assert adaptive_tempering(ll, 1.0, 0.0) == 1.0
    assert tempering_factor(120, 30) == 0.25 and tempering_factor(10, 30) == 1.0


def test_robust_to_a_fraction_of_outlier_beams():
    """A quarter of the beams hit an unmapped obstacle 0.5 m in front of the laser: the true
    pose must still win, and by a margin over poses 0.2 m off."""
    m = box_room()
    scan = true_scan(m, TRUTH, n_beams=200)
    r = scan.ranges_m.copy()
    r[:50] = 0.5
    scan = LaserObservation(r, scan.angles_rad, range_min_m=0.05, range_max_m=8.0)
    model = make_laser_model(params(max_beams=100, tempered_effective_beams=20), m)
    probes = TRUTH + np.array([[0, 0, 0], [0.2, 0, 0], [-0.2, 0, 0], [0, 0.2, 0], [0, -0.2, 0],
                               [0, 0, 0.1], [0, 0, -0.1]])
    ll = model.log_likelihood(probes, scan)
    assert np.argmax(ll) == 0
    assert np.all(ll[0] - ll[1:] > 0.5)


def test_adaptive_model_bounds_the_update_and_records_kappa():
    m = box_room()
    scan = true_scan(m, TRUTH)
    poses = cloud(n=400)
    model = make_laser_model(params(max_beams=60, tempered_effective_beams=60,
                                    tempered_min_ess=0.5), m)
    ll = model.log_likelihood(poses, scan)
    assert isinstance(model, LikelihoodFieldTemperedModel)
    assert model.last_kappa < 1.0
    assert ess_fraction(ll) >= 0.5 - 1e-6
    assert near_truth(poses[np.argmax(ll)])


def test_parameters_are_validated():
    from tagloc_cli.errors import ParamError

    with pytest.raises(ParamError, match="tempered_effective_beams"):
        params(tempered_effective_beams=0)
    with pytest.raises(ParamError, match="tempered_min_ess"):
        params(tempered_min_ess=1.0)


def test_beam_tempered_is_the_tempered_product_of_the_beam_pz():
    from tagloc_cli.mcl.laser import prepare_scan
    from tagloc_cli.mcl.laser_tempered import BeamTemperedModel

    m = box_room()
    scan = true_scan(m, TRUTH, n_beams=90)
    r = scan.ranges_m.copy()
    r[3] = np.inf  # dropped (nav2: pz = 0 adds nothing to its sum)
    r[7] = 0.01  # below range_min: becomes range_max, explained by z_max
    r[11] = 0.4  # a short reading: z_short explains it
    scan = LaserObservation(r, scan.angles_rad, range_min_m=0.05, range_max_m=8.0)
    poses = cloud(n=30)
    p = params(laser_model_type="beam_tempered", max_beams=45, tempered_effective_beams=9)
    model = make_laser_model(p, m)
    assert isinstance(model, BeamTemperedModel)
    got = model.log_likelihood(poses, scan)
    prep = prepare_scan(scan, p, "floor")
    keep = np.isfinite(prep.ranges_m)
    obs = prep.ranges_m[keep]
    exp_r = RangeCaster(m).cast(poses[:, :2], poses[:, 2], prep.bearings_rad[keep], 8.0)
    z = obs[None, :] - exp_r
    pz = (p.z_hit * np.exp(-z * z / (2 * p.sigma_hit**2))
          + (z < 0) * p.z_short * p.lambda_short * np.exp(-p.lambda_short * obs)[None, :]
          + (obs == 8.0)[None, :] * p.z_max + (obs < 8.0)[None, :] * p.z_rand / 8.0)
    want = np.log(pz).sum(axis=1) * 9 / keep.sum()
    # the caster stops rays 8 sigma past the reading: the Gaussian term there is < 1e-14; its
    # exp() runs in float32: ~1.4e-7 per beam's log at these terms, times kappa = 9 / 44 beams
    np.testing.assert_allclose(got, want, rtol=0, atol=44 * 2e-7 * 9 / 44)
    assert near_truth(poses[np.argmax(got)])


def _beam_tempered_kernels(**kw):
    """The beam_tempered model's fast log sums and its per-beam float64 reference, on readings
    that include max-range ones and expected ranges from a hit to far past every reading."""
    from tagloc_cli.mcl.laser_tempered import BeamTemperedModel

    m = box_room()
    model = BeamTemperedModel(params(laser_model_type="beam_tempered", **kw), m)
    rng = np.random.default_rng(4)
    rmax = 8.0
    obs = rng.uniform(0.1, rmax, 61)
    obs[:5] = rmax
    expected = np.clip(obs[None, :] + rng.normal(0, 0.6, (70, obs.size)), 0.0, rmax)
    expected[:, 5:9] = rmax  # far past the reading: the Gaussian term underflows
    expected[:, 9] = obs[9]  # exact hits
    return model._log_pz_sums(obs, rmax), model._log_pz_sums_per_beam(obs, rmax), expected


@pytest.mark.parametrize(("z_rand", "atol_per_beam"), [(0.5, 2e-7), (1e-40, 1e-13)])
def test_beam_tempered_log_of_products_equals_the_sum_of_logs(z_rand, atol_per_beam):
    # 0.5: float32 exp, ~1.4e-7 per beam's log at most; 1e-40: pz can be ~1e-40, so a product
    # may hold only ~16 beams (several per particle), and c < 1e-30 z_hit keeps the float64 exp
    fast, per_beam, expected = _beam_tempered_kernels(z_rand=z_rand)
    want = per_beam(expected)
    for rows in (1, 70, 3):  # the reused buffers (and the segments' starts) grow, then shrink
        got = fast(expected[:rows])
        assert got.shape == (rows,)
        np.testing.assert_allclose(got, want[:rows], rtol=0, atol=61 * atol_per_beam)
    assert not np.array_equal(fast(expected), want)  # it is the fast path, not the reference
    np.testing.assert_allclose(fast(expected), want, rtol=0, atol=61 * atol_per_beam)


def test_beam_tempered_products_are_bounded_by_the_largest_pz_too():
    # a steep short term (lambda_short 1e5, readings of 10 um) makes pz ~1.8e3: 300 beams'
    # product would overflow; the segments follow log(pz_max), so every sum stays finite
    from tagloc_cli.mcl.laser_tempered import BeamTemperedModel

    model = BeamTemperedModel(params(laser_model_type="beam_tempered", lambda_short=1e5), box_room())
    obs = np.full(300, 1e-5)
    expected = np.full((4, 300), 2.0)  # the readings are short: the short term applies
    got = model._log_pz_sums(obs, 8.0)(expected)
    want = model._log_pz_sums_per_beam(obs, 8.0)(expected)
    assert np.isfinite(got).all() and (got > 300 * 7.0).all()  # log(1.8e3) = 7.5 per beam
    np.testing.assert_allclose(got, want, rtol=1e-12)


@pytest.mark.parametrize("z_rand", [0.0, 1e-310])
def test_beam_tempered_without_a_normal_floor_keeps_the_per_beam_logs(z_rand):
    # z_rand = 0: no positive floor under pz, so no product is safe: float64 logs, floored;
    # 1e-310: c is subnormal, below the floor the reference applies
    fast, per_beam, expected = _beam_tempered_kernels(z_rand=z_rand)
    got = fast(expected)
    np.testing.assert_array_equal(got, per_beam(expected))
    assert np.isfinite(got).all()
