"""Filter core: systematic resampling, KLD count, recovery, clusters, injection, determinism."""

import ast
import inspect
import math

import numpy as np
import pytest

from tagloc_cli.mcl import kld, resample
from tagloc_cli.mcl.cluster import cluster_labels
from tagloc_cli.mcl.filter import ParticleFilter
from tagloc_cli.mcl.kld import bin_keys, kld_cut, kld_limit
from tagloc_cli.mcl.params import AmclParams
from tagloc_cli.mcl.resample import systematic_counts


def _sampler(n, rng):
    return np.column_stack([rng.uniform(-10, 10, n), rng.uniform(-10, 10, n),
                            rng.uniform(-np.pi, np.pi, n)])


def test_systematic_resampling_is_unbiased_and_low_variance():
    rng = np.random.default_rng(0)
    w = rng.random(50) ** 3
    w /= w.sum()
    n = 1000
    counts = np.array([systematic_counts(w, n, rng) for _ in range(400)])
    assert np.all(counts.sum(axis=1) == n)
    np.testing.assert_allclose(counts.mean(axis=0), n * w, atol=0.1)
    # systematic: every particle gets floor or ceil of its expected count
    assert np.all(counts >= np.floor(n * w) - 1e-9) and np.all(counts <= np.ceil(n * w) + 1e-9)


def test_resampling_code_has_no_python_loop():
    for fn in (resample.systematic_counts, resample.systematic_resample, kld.kld_cut, kld.kld_limit):
        tree = ast.parse(inspect.getsource(fn))
        assert not any(isinstance(node, (ast.For, ast.While)) for node in ast.walk(tree)), fn


def nav2_resample_limit(k, err, z, nmin, nmax):
    if k <= 1:
        return nmax
    b = 2 / (9 * (k - 1))
    x = 1 - b + math.sqrt(b) * z
    n = math.ceil((k - 1) / (2 * err) * x**3)
    return min(max(n, nmin), nmax)


def test_kld_limit_and_cut_match_nav2_loop():
    for k in (0, 1, 2, 5, 30, 400, 5000):
        assert kld_limit(k, 0.05, 0.99, 500, 2000) == nav2_resample_limit(k, 0.05, 0.99, 500, 2000)
    rng = np.random.default_rng(1)
    for spread in (0.2, 2.0, 8.0):
        poses = rng.normal(0, spread, (3000, 3))
        keys = bin_keys(poses, 0.5, math.radians(10))
        seen, n_loop = set(), len(keys)
        for i, key in enumerate(keys):  # pf_update_resample's stopping rule, one draw at a time
            seen.add(int(key))
            if i + 1 > nav2_resample_limit(len(seen), 0.05, 0.99, 100, 3000):
                n_loop = i + 1
                break
        assert kld_cut(keys, 0.05, 0.99, 100, 3000) == n_loop


def test_kld_count_in_bounds_and_grows_with_spread():
    params = AmclParams.from_mapping({"min_particles": 200, "max_particles": 5000})
    counts = []
    for spread in (0.05, 0.5, 3.0):
        f = ParticleFilter(params, np.random.default_rng(2), _sampler)
        f.init_gaussian([0, 0, 0], np.diag([spread**2, spread**2, (spread / 3) ** 2]))
        f.resample()
        assert params.min_particles <= f.n <= params.max_particles
        counts.append(f.n)
    # nav2's loop stops once the count *exceeds* the bound: min_particles + 1
    assert counts[0] == params.min_particles + 1
    assert counts[0] < counts[1] < counts[2]


def test_recovery_averages_and_random_injection():
    params = AmclParams.from_mapping({"recovery_alpha_slow": 0.1, "recovery_alpha_fast": 0.5,
                                      "min_particles": 1000, "max_particles": 1000})
    f = ParticleFilter(params, np.random.default_rng(3), _sampler)
    f.init_gaussian([0, 0, 0], np.eye(3) * 0.01)
    assert f.w_diff == 0.0
    f.update(np.full(f.n, math.log(0.8)))  # first update sets both to w_avg = sum(w p) / N
    w_avg1 = 0.8 / f.n
    assert math.exp(f.log_w_slow) == pytest.approx(w_avg1)
    assert math.exp(f.log_w_fast) == pytest.approx(w_avg1)
    f.update(np.full(f.n, math.log(0.2)))
    w_avg2 = 0.2 / f.n
    slow = w_avg1 + 0.1 * (w_avg2 - w_avg1)
    fast = w_avg1 + 0.5 * (w_avg2 - w_avg1)
    assert math.exp(f.log_w_slow) == pytest.approx(slow)
    assert math.exp(f.log_w_fast) == pytest.approx(fast)
    assert f.w_diff == pytest.approx(1 - fast / slow)
    f.resample()
    expected = (1 - fast / slow) * 1000
    assert abs(f.last_n_random - expected) < 5 * math.sqrt(expected)
    assert f.log_w_slow == -math.inf and f.log_w_fast == -math.inf  # nav2 resets after injecting


def test_update_with_no_finite_likelihood_resets_to_uniform():
    f = ParticleFilter(AmclParams(), np.random.default_rng(0))
    f.init_gaussian([0, 0, 0], np.eye(3))
    first = f.log_weights
    assert f.update(-(f.poses[:, 0] ** 2)) and f.log_weights is not first
    assert not f.update(np.full(f.n, -np.inf))
    np.testing.assert_allclose(f.weights, 1.0 / f.n)
    # the shared uniform pair of set_particles (read-only), with the bits np.full gave, and
    # n_eff's fast path agrees with the general one
    assert f.log_weights is first and not f.log_weights.flags.writeable
    assert f.log_weights.tobytes() == np.full(f.n, -math.log(f.n)).tobytes()
    assert f.n_eff == float(1.0 / np.sum(np.exp(2.0 * f.log_weights.copy())))
    # another count (explicit weights build no uniform pair): a pair of that count
    f.set_particles(f.poses[:37], np.zeros(37))
    assert not f.update(np.full(37, np.nan))
    assert f.log_weights is f._uniform_lw
    assert f.log_weights.tobytes() == np.full(37, -math.log(37)).tobytes()
    assert f._weights().tobytes() == np.exp(np.full(37, -math.log(37))).tobytes()


def test_estimate_picks_the_heavier_cluster_and_wraps_yaw():
    rng = np.random.default_rng(4)
    params = AmclParams()
    f = ParticleFilter(params, rng)
    a = np.column_stack([rng.normal(2, 0.05, 300), rng.normal(1, 0.05, 300),
                         np.pi + rng.normal(0, 0.05, 300)])  # yaw straddles +-pi
    b = np.column_stack([rng.normal(-3, 0.05, 300), rng.normal(4, 0.05, 300), rng.normal(0, 0.05, 300)])
    lw = np.concatenate([np.full(300, math.log(2.0)), np.zeros(300)])
    f.set_particles(np.vstack([a, b]), lw)
    est = f.estimate()
    assert est.n_clusters == 2
    assert est.cluster_weight == pytest.approx(2 / 3)
    assert est.pose[:2] == pytest.approx([2, 1], abs=0.02)
    assert abs(math.remainder(est.pose[2] - math.pi, 2 * math.pi)) < 0.02
    assert est.cluster_cov[2, 2] == pytest.approx(0.05**2, rel=0.3)
    assert est.cov[0, 0] > 1.0  # the whole set (nav2's published covariance) spans both clouds
    labels, n = cluster_labels(a, 0.5, math.radians(10))
    assert n == 1 and np.all(labels == 0)


def test_inject_replaces_the_lowest_weights():
    f = ParticleFilter(AmclParams(), np.random.default_rng(5))
    f.set_particles(np.zeros((10, 3)), np.arange(10.0))
    slots = f.inject(np.ones((3, 3)))
    assert sorted(slots.tolist()) == [0, 1, 2]
    assert np.allclose(f.poses[:3], 1.0)
    assert f.weights.sum() == pytest.approx(1.0)
    with pytest.raises(ValueError):
        f.inject(np.zeros((11, 3)))


def test_same_seed_same_particles():
    def run(seed):
        params = AmclParams.from_mapping({"recovery_alpha_slow": 0.01, "recovery_alpha_fast": 0.3})
        f = ParticleFilter(params, np.random.default_rng(seed), _sampler)
        f.init_gaussian([1, 2, 0.5], np.diag([0.5, 0.5, 0.2]))
        for i in range(3):
            f.update(-((f.poses[:, 0] - 1) ** 2) * (i + 1))
            f.resample()
        return f.poses.copy(), f.log_weights.copy()
    a, b, c = run(11), run(11), run(12)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])


def test_selective_resampling_skips_when_neff_is_high():
    params = AmclParams.from_mapping({"selective_resampling": True})
    f = ParticleFilter(params, np.random.default_rng(6))
    f.init_gaussian([0, 0, 0], np.eye(3) * 0.1)
    assert not f.resample()  # uniform weights: n_eff == N
    f.update(np.where(np.arange(f.n) < 10, 0.0, -50.0))
    assert f.n_eff < f.n / 2 and f.resample()


def _flood_fill_clusters(poses, bin_xy, bin_yaw):
    """pf_kdtree_cluster written plainly: occupied bins touching in x, y and (wrapped) yaw."""
    bins = kld.bin_indices(poses, bin_xy, bin_yaw)
    nyaw = kld.n_yaw_bins(bin_yaw)
    occupied = {tuple(b) for b in bins.tolist()}
    label: dict[tuple, int] = {}
    for start in sorted(occupied):
        if start in label:
            continue
        label[start] = len(set(label.values()))
        stack = [start]
        while stack:
            x, y, a = stack.pop()
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    for da in (-1, 0, 1):
                        nb = (x + dx, y + dy, (a + da) % nyaw)
                        if nb in occupied and nb not in label:
                            label[nb] = label[start]
                            stack.append(nb)
    return [label[tuple(b)] for b in bins.tolist()]


def test_cluster_labels_match_a_plain_flood_fill():
    rng = np.random.default_rng(11)
    for trial in range(40):
        n = int(rng.integers(1, 400))
        centres = rng.uniform(-5, 5, (int(rng.integers(1, 5)), 3))
        poses = centres[rng.integers(0, len(centres), n)] + rng.normal(0, rng.choice([0.1, 0.6, 2.0]),
                                                                       (n, 3))
        poses[:, 2] = np.mod(poses[:, 2] + math.pi, 2 * math.pi) - math.pi
        bin_xy, bin_yaw = float(rng.choice([0.5, 1.0])), float(rng.choice([math.radians(10), 1.0]))
        labels, n_clusters = cluster_labels(poses, bin_xy, bin_yaw)
        want = _flood_fill_clusters(poses, bin_xy, bin_yaw)
        assert n_clusters == len(set(want)), trial
        # the same partition (labels may be numbered differently)
        pairs = set(zip(labels.tolist(), want, strict=True))
        assert len(pairs) == n_clusters, trial


def test_cluster_labels_of_compact_clouds_and_of_bins_two_steps_apart():
    """A cloud whose bins are at most one step apart on every axis is one cluster (its bins all
    touch: the estimate's shortcut); two steps apart on one axis with the bins between empty,
    two clusters."""
    rng = np.random.default_rng(3)
    bin_xy, bin_yaw = 0.5, math.radians(10)
    for trial in range(30):
        # straddling a bin corner in x, y and yaw: up to 8 occupied bins
        corner = np.array([0.5 * int(rng.integers(-8, 8)), 0.5 * int(rng.integers(-8, 8)),
                           math.radians(10) * int(rng.integers(-17, 17)) + 1e-3])
        n = int(rng.integers(1, 300))
        poses = corner + rng.uniform(-0.24, 0.24, (n, 3)) * [1.0, 1.0, math.radians(10) / 0.5]
        labels, n_clusters = cluster_labels(poses, bin_xy, bin_yaw)
        assert n_clusters == 1 and labels.dtype == np.int64 and not labels.any(), trial
        assert len(set(_flood_fill_clusters(poses, bin_xy, bin_yaw))) == 1, trial
    poses = np.array([[0.1, 0.1, 0.05], [0.2, 0.3, 0.05], [1.1, 0.2, 0.05], [1.2, 0.4, 0.05]])
    labels, n_clusters = cluster_labels(poses, bin_xy, bin_yaw)
    assert n_clusters == 2 and labels.tolist() == [0, 0, 1, 1]


def test_uniform_weights_cluster_weight_is_their_running_sum_bit_for_bit():
    """After a resampling the weights are n copies of 1/n: the estimate's cluster weight (one
    cluster) is their in-order sum, cached per (value, n), the same bits as the cumsum of the
    array (which for 2 000 is not 1.0: the cache must not shortcut to it)."""
    rng = np.random.default_rng(2)
    pf = ParticleFilter(AmclParams(), rng)
    pf.set_particles(np.column_stack([rng.normal(1.0, 0.05, 2000), rng.normal(2.0, 0.05, 2000),
                                      rng.normal(0.3, 0.02, 2000)]))
    assert pf.log_weights is pf._uniform_lw
    e = pf.estimate()
    assert e.n_clusters == 1
    want = float(np.cumsum(pf.weights)[-1])
    assert want != 1.0
    assert e.cluster_weight == want
    # the same weights as a plain array (not the uniform object): the general path agrees
    pf.log_weights = pf.log_weights.copy()
    assert pf.estimate().cluster_weight == want
    # a different count is a different sum (the cache is keyed on n too)
    pf.set_particles(pf.poses[:700].copy())
    assert pf.estimate().cluster_weight == float(np.cumsum(pf.weights)[-1])


@pytest.mark.parametrize("n", [1, 7, 700, 2000, 10001])
def test_uniform_weights_estimate_is_the_general_paths_bit_for_bit(n):
    """The estimate of uniform weights (after a resampling) takes its normalized weights and
    n_eff from caches keyed on (value, n): pose, covariances and n_eff are the general path's
    (the same weights as a plain array) bit for bit, for one cluster and for two."""
    rng = np.random.default_rng(n)
    for spread in (0.05, 3.0):  # one cluster; several
        pf = ParticleFilter(AmclParams(), rng)
        pf.set_particles(np.column_stack([rng.normal(1.0, spread, n), rng.normal(2.0, spread, n),
                                          rng.normal(0.3, 0.02, n)]))
        assert pf.log_weights is pf._uniform_lw
        fast = pf.estimate()
        pf.log_weights = pf.log_weights.copy()  # the general path: not the uniform object
        pf._n_eff_cache = None
        slow = pf.estimate()
        assert fast.n_clusters == slow.n_clusters
        for a, b in ((fast.pose, slow.pose), (fast.cov, slow.cov),
                     (fast.cluster_cov, slow.cluster_cov)):
            np.testing.assert_array_equal(a, b)
        assert fast.n_eff == slow.n_eff and fast.cluster_weight == slow.cluster_weight
        if n > 100:
            assert (fast.n_clusters > 1) == (spread > 1.0)


@pytest.mark.parametrize("n", [1, 2, 7, 2000])
def test_shuffle_in_place_is_the_take_of_a_permutation_with_the_same_draws(n):
    # resample shuffles its systematic indices in place where it took them at a permutation:
    # the same Fisher-Yates swaps (numpy's permutation(n) shuffles arange(n)), the same stream
    idx = np.sort(np.random.default_rng(n).integers(0, n, n))
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    want = idx.take(a.permutation(n))
    got = idx.copy()
    b.shuffle(got)
    assert np.array_equal(got, want)
    assert a.random() == b.random()


def test_uniform_weights_are_kept_read_only_across_resamplings_of_one_count():
    params = AmclParams.from_mapping({"min_particles": 300, "max_particles": 300})
    f = ParticleFilter(params, np.random.default_rng(4))
    f.init_gaussian([0, 0, 0], np.eye(3) * 0.1)
    first = f.log_weights
    for i in range(3):
        f.update(-(f.poses[:, 0] ** 2) * (i + 1))
        assert f.log_weights is not first
        assert f.resample()
        assert f.log_weights is first  # the same array: nothing rebuilt
        assert not f.log_weights.flags.writeable and not f._weights().flags.writeable
        assert f.log_weights.tobytes() == np.full(300, -math.log(300)).tobytes()
        assert f._weights().tobytes() == np.exp(np.full(300, -math.log(300))).tobytes()
    with pytest.raises(ValueError):
        f.log_weights[0] = 0.0  # a caller cannot change the shared array
    f.set_particles(np.zeros((5, 3)))  # another count: new arrays
    assert f.log_weights.tobytes() == np.full(5, -math.log(5)).tobytes()


def test_converged_is_the_test_of_the_resampled_poses_made_when_read(monkeypatch):
    from tagloc_cli.mcl import filter as filter_mod
    from tagloc_cli.mcl.laser import set_converged
    from tagloc_cli.mcl.motion import DifferentialMotionModel

    calls = []
    monkeypatch.setattr(filter_mod, "set_converged",
                        lambda p, d: calls.append(p) or set_converged(p, d))
    params = AmclParams.from_mapping({"converged_dist_m": 0.3})
    f = ParticleFilter(params, np.random.default_rng(5))
    f.init_gaussian([0, 0, 0], np.diag([0.001, 0.001, 0.01]))
    assert f.converged is False  # after an initialisation, as pf.c
    f.update(-(f.poses[:, 0] ** 2))
    f.resample()
    resampled = f.poses
    assert calls == []  # not tested until read
    # a motion after the resampling does not change what the flag says
    f.predict(DifferentialMotionModel(0, 0, 0, 0), [0, 0, 0], [5.0, 0, 0])
    assert f.converged is True and len(calls) == 1 and calls[0] is resampled
    assert f.converged is True and len(calls) == 1  # tested once
    f.init_gaussian([0, 0, 0], np.diag([4.0, 4.0, 0.01]))
    f.update(np.zeros(f.n))
    f.resample()
    assert f.converged is False and calls[-1] is f.poses
    f.converged = True  # the tag fusion may set it
    assert f.converged is True
