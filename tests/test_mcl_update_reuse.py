"""Work the filter update reuses instead of redoing, against the update that redoes it.

wrap_angle is idempotent on its own outputs (so wrapped yaws are not wrapped again); a filter
whose motion model declares ``wraps_yaw`` skips those wraps, reuses the KLD bins in the
clustering and carries the yaws' cos / sin through resampling, and runs bit for bit as one that
recomputes everything; FieldSum's per-beam-count
matrix, kept between calls, is refilled for every scan.
"""

import math
from typing import ClassVar

import numpy as np

from tagloc_cli.geometry import wrap_angle
from tagloc_cli.mcl.cluster import cluster_labels
from tagloc_cli.mcl.field_sum import FieldSum
from tagloc_cli.mcl.filter import ParticleFilter
from tagloc_cli.mcl.kld import bin_columns
from tagloc_cli.mcl.motion import DifferentialMotionModel
from tagloc_cli.mcl.params import AmclParams


def _bits(a):
    return np.ascontiguousarray(a).view(np.uint8)


def test_wrap_angle_is_idempotent_on_its_outputs():
    rng = np.random.default_rng(0)
    pieces = [rng.standard_normal(20000) * s for s in (1e-300, 1e-12, 1e-3, 1.0, 3.0, 7.0, 1e4)]
    # values a few ulps around -pi, -pi/2, 0, pi/2 and pi, and the borders themselves
    for v in (-math.pi, -math.pi / 2, 0.0, math.pi / 2, math.pi, 2 * math.pi, -2 * math.pi):
        near = [v]
        for direction in (-math.inf, math.inf):
            x = v
            for _ in range(40):
                x = math.nextafter(x, direction)
                near.append(x)
        pieces.append(np.array(near))
    a = np.concatenate(pieces)
    w = wrap_angle(a)
    assert np.array_equal(_bits(wrap_angle(w)), _bits(w))
    # not every in-range value is an output: a yaw below the grid of (a + pi) - pi changes
    assert wrap_angle(np.array([1e-20]))[0] != 1e-20


class _NoClaim:
    """The differential model without its ``wraps_yaw`` claim: the filter wraps everything."""

    def __init__(self, model):
        self.model = model

    def sample(self, poses, odom_prev, odom_now, rng):
        return self.model.sample(poses, odom_prev, odom_now, rng)


def _sampler(n, rng):
    # yaws in (-3, 3) with every bit in use: not wrap_angle outputs (the filter must wrap them)
    return np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n),
                            3.0 * np.tanh(rng.standard_normal(n))])


def _run(motion, params, share_trig, steps=12):
    pf = ParticleFilter(params, np.random.default_rng(7), _sampler)
    pf.init_gaussian([0.3, -0.2, 3.0], np.diag([0.4, 0.3, 0.5]))  # yaws across +-pi
    rng = np.random.default_rng(8)
    out = []
    odom = np.zeros(3)
    for i in range(steps):
        now = np.add(odom, [0.1, 0.02, 0.15 * (-1) ** i])
        pf.predict(motion, odom, now)
        odom = now
        x, y, yaw = pf.poses.T
        # the laser's use of the shared cos / sin (or its own), then the estimate's
        cos = pf.cos_sin()[0] if share_trig else np.cos(yaw)
        # (the last term: a falling average likelihood, so that recovery draws random poses)
        pf.update(-((x - 0.1 * i) ** 2 + y**2) / 0.2 - rng.uniform(0, 3, pf.n) - cos - i * i)
        pf.resample()
        e = pf.estimate()
        if share_trig:
            # what the filter carried equals what it would compute afresh
            yaw = pf.poses[:, 2]
            assert np.array_equal(_bits(wrap_angle(yaw)), _bits(yaw))
            cs = pf.cos_sin()
            assert np.array_equal(_bits(cs), _bits(np.stack([np.cos(yaw), np.sin(yaw)])))
            pf._trig = pf._bins = pf._wrapped = None
            fresh = pf.estimate()
            for a, b in zip((e.pose, e.cov, e.cluster_cov, e.cluster_weight, e.n_clusters),
                            (fresh.pose, fresh.cov, fresh.cluster_cov, fresh.cluster_weight,
                             fresh.n_clusters), strict=True):
                assert np.array_equal(_bits(np.asarray(a)), _bits(np.asarray(b)))
        out.append((pf.poses.copy(), pf.log_weights.copy(), e.pose, e.cov, e.cluster_cov,
                    e.cluster_weight, e.n_clusters, e.n_eff, pf.last_n_random))
    return out


def test_skipped_wraps_and_reused_bins_change_no_bit():
    model = DifferentialMotionModel(0.2, 0.2, 0.2, 0.2)
    assert model.wraps_yaw
    recovery = {"recovery_alpha_slow": 0.05, "recovery_alpha_fast": 0.5}
    for extra in ({"min_particles": 400, "max_particles": 400},
                  {"min_particles": 50, "max_particles": 3000, "kld_bin_xy_m": 0.2},
                  {"min_particles": 50, "max_particles": 3000, **recovery}):
        params = AmclParams.from_mapping(extra)
        fast, slow = _run(model, params, True), _run(_NoClaim(model), params, False)
        for a, b in zip(fast, slow, strict=True):
            for x, y in zip(a, b, strict=True):
                assert np.array_equal(_bits(np.asarray(x)), _bits(np.asarray(y)))
        if extra["min_particles"] < extra["max_particles"]:
            assert len({step[0].shape[0] for step in fast}) > 1  # KLD did cut the set
            assert max(step[6] for step in fast) > 1  # the clustering had a graph to work on
        if "recovery_alpha_fast" in extra:
            assert sum(step[8] for step in fast) > 0  # random particles replaced some parents


def test_reused_bins_are_the_clustering_of_the_poses():
    params = AmclParams.from_mapping({"min_particles": 50, "max_particles": 3000})
    pf = ParticleFilter(params, np.random.default_rng(1))
    pf.init_gaussian([0.0, 0.0, -3.1], np.diag([1.0, 1.0, 0.3]))
    pf.predict(DifferentialMotionModel(0.2, 0.2, 0.2, 0.2), np.zeros(3), [0.2, 0.0, 0.1])
    pf.update(-pf.poses[:, 0] ** 2)
    assert pf.resample(force=True)
    assert pf._bins is not None and pf._bins[0] is pf.poses
    labels, k = cluster_labels(pf.poses, params.kld_bin_xy_m, params.kld_bin_yaw_rad)
    got, got_k = cluster_labels(pf.poses, params.kld_bin_xy_m, params.kld_bin_yaw_rad,
                                cols=pf._bins[1])
    assert got_k == k and np.array_equal(got, labels)
    # an injection replaces the poses: the bins are not reused for them
    pf.inject(np.zeros((3, 3)))
    assert pf._bins[0] is not pf.poses
    e = pf.estimate()
    assert e.n_particles == pf.n


def test_field_sum_refills_its_kept_matrix_for_every_scan():
    rows, cols = 30, 40
    rng = np.random.default_rng(2)
    table = rng.uniform(0, 1, (rows + 2) * (cols + 2)).astype(np.float32)
    q = np.empty((4, 50), dtype=np.float32)
    yaw = rng.uniform(-3, 3, 50)
    q[0], q[1] = np.cos(yaw), np.sin(yaw)
    q[2] = rng.uniform(1, cols, 50)
    q[3] = rng.uniform(1, rows, 50)
    kept = FieldSum(rows, cols)
    for _ in range(3):
        r = rng.uniform(0, 25, 17)
        b = rng.uniform(-math.pi, math.pi, 17)
        assert np.array_equal(kept.sum_q(table, q, r, b), FieldSum(rows, cols).sum_q(table, q, r, b))


class _Prefix(ParticleFilter):
    """A filter whose KLD cut starts from a given prefix guess (``last``), recording whether each
    cut was decided inside the prefix or needed the whole set."""

    last: int = 0
    counts: ClassVar[dict[str, int]] = {"decided": 0, "whole": 0}

    def _kld_guess(self):
        return 2 * max(self.last, self.params.min_particles)

    def _kld_cut(self, cand):
        n_keep, cols = super()._kld_cut(cand)
        guess = self._kld_guess()
        self.counts["decided" if guess < cand.shape[0] and n_keep < guess else "whole"] += 1
        assert all(c.shape[0] >= n_keep for c in cols)
        # the columns of a prefix extended by the rest's: those of the rows they cover
        p = self.params
        want = bin_columns(cand[:cols[0].shape[0]], p.kld_bin_xy_m, p.kld_bin_yaw_rad)
        assert all(np.array_equal(c, w) for c, w in zip(cols, want, strict=True))
        return n_keep, cols


def test_kld_cut_of_a_prefix_is_the_cut_of_all_candidates(monkeypatch):
    model = DifferentialMotionModel(0.2, 0.2, 0.2, 0.2)
    params = AmclParams.from_mapping({"min_particles": 30, "max_particles": 3000,
                                      "kld_bin_xy_m": 0.2})
    runs = {}
    for last in (10**9, 0, 800, 1200):  # the whole set always; a prefix too short; longer ones
        monkeypatch.setattr(_Prefix, "last", last)
        monkeypatch.setattr(_Prefix, "counts", {"decided": 0, "whole": 0})
        runs[last] = (_run_with(_Prefix, model, params), _Prefix.counts["decided"],
                      _Prefix.counts["whole"])
    ref = runs[10**9][0]
    assert runs[10**9][1] == 0  # the reference never cut a prefix
    for last in (0, 800, 1200):
        for a, b in zip(runs[last][0], ref, strict=True):
            for x, y in zip(a, b, strict=True):
                assert np.array_equal(_bits(np.asarray(x)), _bits(np.asarray(y)))
    assert runs[800][1] > 0 and runs[1200][1] > 0  # cuts decided inside a prefix
    assert runs[0][1] == 0 and runs[800][2] > 0  # and prefixes too short for the cut
    # the filter's own guess (twice its count, i.e. the last cut): the same results, and
    # candidates binned as prefixes shorter than the whole set
    from tagloc_cli.mcl import filter as filter_mod

    cuts = []  # (rows binned, rows kept) of each kld_keep call
    real = filter_mod.kld_keep

    def spy(head, *args, **kw):
        cuts.append((head.shape[0], real(head, *args, **kw)))
        return cuts[-1][1]

    monkeypatch.setattr(filter_mod, "kld_keep", spy)
    own = _run_with(ParticleFilter, model, params)
    for a, b in zip(own, ref, strict=True):
        for x, y in zip(a, b, strict=True):
            assert np.array_equal(_bits(np.asarray(x)), _bits(np.asarray(y)))
    assert any(keep < size < params.max_particles for size, keep in cuts)  # decided in a prefix


def _run_with(pf_class, motion, params, steps=10):
    pf = pf_class(params, np.random.default_rng(3), _sampler)
    pf.init_gaussian([0.0, 0.0, 0.5], np.diag([0.3, 0.3, 0.2]))
    out = []
    odom = np.zeros(3)
    for i in range(steps):
        now = np.add(odom, [0.1, 0.0, 0.05])
        pf.predict(motion, odom, now)
        odom = now
        x, y, _ = pf.poses.T
        pf.update(-((x - 0.05 * i) ** 2 + y**2) * (2.0 + 10 * i))  # the cloud narrows: the cut falls
        pf.resample(force=True)
        e = pf.estimate()
        out.append((pf.poses.copy(), e.pose, e.cov, e.n_clusters, pf.n))
    return out


def _far_cloud(m=10_000, seed=4):
    """Candidates ~524 km out (x bins beyond 2^20 at 0.5 m), 21 x 4 bins of one yaw, and two
    outliers (draws 3 and 7) that make the bins' box fit a dense grid for all of them but not for
    their first 1 000 (the sorted path)."""
    rng = np.random.default_rng(seed)
    p = np.column_stack([524_290.0 + rng.uniform(0.0, 10.5, m), rng.uniform(0.0, 2.0, m),
                         np.full(m, 0.1)])
    p[3] = [524_250.0, 0.0, 0.0]
    p[7] = [524_290.0, 75.0, 0.0]
    return p


def _nav2_keep(p, params):
    """nav2's loop over the draws with a set of the bin triples (no packing, no clipping)."""
    from tagloc_cli.mcl.kld import bin_indices, kld_limit

    seen = set()
    for n, row in enumerate(map(tuple, bin_indices(p, params.kld_bin_xy_m, params.kld_bin_yaw_rad).tolist()), 1):
        seen.add(row)
        if n > int(kld_limit(len(seen), params.pf_err, params.pf_z, params.min_particles,
                              params.max_particles)):
            return n
    return p.shape[0]


def test_kld_cut_counts_far_bins_alike_on_the_dense_and_sorted_paths():
    """Bins beyond +-2^20 (524 km at 0.5 m): the sorted path counts each bin once, as the dense
    grid and nav2 do (it packed clipped bins, merging every x bin past 2^20 into one), so a
    prefix's cut is the whole set's."""
    from tagloc_cli.mcl.kld import bin_columns, dense_bins, kld_keep

    params = AmclParams.from_mapping({"min_particles": 500, "max_particles": 10_000,
                                      "pf_err": 0.01})
    bxy, byaw = params.kld_bin_xy_m, params.kld_bin_yaw_rad
    cand = _far_cloud()
    head = cand[:1000]
    assert dense_bins(*bin_columns(head, bxy, byaw), 36) is None  # the sorted path
    assert dense_bins(*bin_columns(cand, bxy, byaw), 36) is not None  # the dense one
    args = (bxy, byaw, params.pf_err, params.pf_z, params.min_particles, params.max_particles)
    assert kld_keep(head, *args) == _nav2_keep(head, params) == 1000
    want = _nav2_keep(cand, params)
    assert kld_keep(cand, *args) == want == 4893
    # the filter cuts a prefix of 2 x 500 first: not decided there, so the whole set's cut
    pf = ParticleFilter(params, np.random.default_rng(0))
    pf.set_particles(cand[:500])
    n_keep, cols = pf._kld_cut(cand.copy())
    assert n_keep == want and all(c.shape[0] >= n_keep for c in cols)
    # a box too wide for the packed keys' 21 bits (outliers 2^22 bins apart): still exact
    wide = cand[:3000].copy()
    wide[5] = [-1.1e6, 0.0, 0.0]
    wide[9] = [1.1e6, -1.1e6, 0.0]
    assert dense_bins(*bin_columns(wide, bxy, byaw), 36) is None
    assert kld_keep(wide, *args) == _nav2_keep(wide, params)
