"""The adaptive injection width (tag_single_inflation_adaptive): the single-tag inflation of the
injected particles estimated from how well fixes of different tags agree (fusion.policy)."""

from __future__ import annotations

import numpy as np

from tagloc_cli import geometry as geo
from tagloc_cli.diagnostics import Counters
from tagloc_cli.fusion.params import FusionParams
from tagloc_cli.fusion.policy import LazyEstimate, UpdatePolicy
from tagloc_cli.maps import OccupancyMap
from tagloc_cli.mcl.amcl import Amcl
from tagloc_cli.mcl.params import AmclParams
from tagloc_cli.tags.fix import TagFix

S = 1_000_000_000
RAW = np.diag([0.05 ** 2, 0.08 ** 2, 0.03 ** 2])  # a single tag's propagated covariance


def _amcl() -> Amcl:
    g = np.zeros((80, 240), dtype=np.int8)
    g[:2, :] = g[-2:, :] = 100
    g[:, :2] = g[:, -2:] = 100
    amcl = Amcl(AmclParams(), OccupancyMap(grid=g, resolution_m=0.05, origin=np.zeros(3)),
                np.random.default_rng(0))
    amcl.initialize_gaussian([3.0, 2.0, 0.0], np.diag([0.01, 0.01, 0.002]))
    return amcl


def _fix(tag: int, stamp_ns: int, pose: np.ndarray) -> TagFix:
    return TagFix(tag_id=tag, stamp_ns=stamp_ns, pose=np.asarray(pose, dtype=np.float64), cov=RAW.copy(),
                  distance_m=2.0, reprojection_error_px=0.3, ambiguous=False, decision_margin=50.0)


def _drive(policy: UpdatePolicy, amcl: Amcl, n: int, tag_error_m: dict[int, float], speed_mps: float = 0.0,
           rng: np.random.Generator | None = None, n_tags: int = 4) -> list[float]:
    """``n`` updates 0.5 s apart, each with one single-tag fix of tags 1, 2, 3, ... in turn (two
    updates per tag, ``n_tags`` in a cycle); tag k's fix is off by ``tag_error_m[k]`` along x (a wrong tag map), plus
    1 mm noise. The robot drives along x at ``speed_mps`` (its odometry exact). Returns the
    injection scale after each update."""
    rng = rng or np.random.default_rng(1)
    out = []
    for k in range(n):
        t = int((1 + 0.5 * k) * S)
        odom = np.array([speed_mps * 0.5 * k, 0.0, 0.0])
        tag = 1 + (k // 2) % n_tags
        truth = np.array([3.0 + odom[0], 2.0, 0.0])
        pose = truth + np.array([tag_error_m.get(tag, 0.0), 0.0, 0.0]) + 0.001 * rng.standard_normal(3)
        fix = _fix(tag, t, pose)
        cov = RAW * policy.p.tag_single_inflation  # as fixes.py hands it (above the floors here)
        policy.apply(amcl, t, odom, [(fix, pose, cov)], LazyEstimate(amcl))
        out.append(policy.inject_scale())
    return out


def _policy(**params: object) -> UpdatePolicy:
    return UpdatePolicy(FusionParams.from_mapping({"tag_update": "resample", **params}), Counters())


def _capture_injections(policy: UpdatePolicy) -> list[np.ndarray]:
    """The covariance of every injection ``policy`` makes from now on (the objects passed)."""
    covs: list[np.ndarray] = []
    orig = policy.inject

    def inject(amcl, pose, cov, estimate=None):
        covs.append(cov)
        orig(amcl, pose, cov, estimate)

    policy.inject = inject  # type: ignore[method-assign]
    return covs


def test_off_by_default_the_injection_uses_the_fixed_inflation():
    policy, amcl = _policy(), _amcl()
    assert policy.p.tag_single_inflation_adaptive is False
    covs = _capture_injections(policy)
    given = []
    for k in range(20):  # a consistent map, which the option would narrow to scale 1
        t, tag = int((1 + 0.5 * k) * S), 1 + (k // 2) % 4
        pose, cov = np.array([3.0, 2.0, 0.0]), RAW * 4.0
        given.append(cov)
        policy.apply(amcl, t, np.zeros(3), [(_fix(tag, t, pose), pose, cov)], LazyEstimate(amcl))
    assert len(covs) == 20 and all(c is g for c, g in zip(covs, given, strict=True))
    fix, cov = _fix(1, S, np.array([3.0, 2.0, 0.0])), RAW * 4.0
    assert policy.injection_cov(fix, cov) is cov
    assert all("inject_scale" not in e for e in policy.fixes_log)


def test_a_consistent_tag_map_narrows_the_injection_to_the_propagated_covariance():
    policy, amcl = _policy(tag_single_inflation_adaptive=True), _amcl()
    scales = _drive(policy, amcl, 24, {})
    # the fixed inflation until 8 pairs of different tags were seen: each fix is paired with the
    # recent fixes of other tags (updates 2, 3: two pairs each with tag 1; update 4: four more)
    assert scales[:4] == [4.0] * 4
    assert scales[4:] == [1.0] * 20
    fix = _fix(2, 20 * S, np.array([3.0, 2.0, 0.0]))
    np.testing.assert_allclose(policy.injection_cov(fix, RAW * 4.0), RAW)
    assert policy.fixes_log[-1]["inject_scale"] == 1.0
    # the particles drawn around the last fix have the propagated spread, not twice it
    n0 = amcl.filter.n
    captured: list[np.ndarray] = []
    orig = amcl.filter.inject
    amcl.filter.inject = lambda poses, *a, **k: (captured.append(np.array(poses)), orig(poses, *a, **k))[1]
    policy.inject(amcl, fix.pose, policy.injection_cov(fix, RAW * 4.0))
    assert amcl.filter.n == n0
    sd_x = float(np.std(captured[0][:, 0]))
    assert 0.03 < sd_x < 0.07  # RAW's 0.05 m (the inflated one's is 0.10 m)


def test_a_wrong_tag_map_keeps_the_inflation():
    policy, amcl = _policy(tag_single_inflation_adaptive=True), _amcl()
    # neighbouring tags surveyed 0.15 m apart from where they are, as the realistic survey
    scales = _drive(policy, amcl, 24, {1: 0.15, 2: -0.1, 3: 0.12, 4: -0.15})
    assert scales == [4.0] * 24


def test_the_scale_is_clipped_between_one_and_the_inflation():
    policy, amcl = _policy(tag_single_inflation_adaptive=True), _amcl()
    # two tags 0.12 m apart: every pair's normalized difference² 0.12² / (2 · 0.05²) = 2.9, so
    # the scale is 2.9 / 2.37 (χ²(3)'s median)
    scales = _drive(policy, amcl, 40, {1: 0.06, 2: -0.06}, n_tags=2)
    assert abs(scales[-1] - 2.88 / 2.366) < 0.1
    fix = _fix(2, 30 * S, np.array([3.0, 2.0, 0.0]))
    np.testing.assert_allclose(policy.injection_cov(fix, RAW * 4.0), RAW * scales[-1])


def test_one_tag_agreeing_with_itself_is_no_evidence():
    policy, amcl = _policy(tag_single_inflation_adaptive=True), _amcl()
    for k in range(20):  # tag 1 alone, 0.3 m off but consistent: no pair of different tags
        t = int((1 + 0.5 * k) * S)
        pose = np.array([3.3, 2.0, 0.0])
        policy.apply(amcl, t, np.zeros(3), [(_fix(1, t, pose), pose, RAW * 4.0)], LazyEstimate(amcl))
    assert policy.inject_scale() == 4.0


def test_the_older_fix_is_carried_by_odometry_before_the_comparison():
    policy, amcl = _policy(tag_single_inflation_adaptive=True), _amcl()
    # the robot drives 0.5 m between updates; fixes agree only once carried
    scales = _drive(policy, amcl, 24, {}, speed_mps=1.0)
    assert scales[-1] == 1.0


def test_a_multi_tag_frame_and_the_floors_keep_their_covariance():
    policy, amcl = _policy(tag_single_inflation_adaptive=True, tag_min_sigma_xy_m=0.1), _amcl()
    _drive(policy, amcl, 24, {})
    assert policy.inject_scale() == 1.0
    fused = TagFix(tag_id=-1, stamp_ns=S, pose=np.zeros(3), cov=RAW / 2, distance_m=2.0,
                   reprojection_error_px=0.3, ambiguous=False, decision_margin=50.0, tag_ids=(1, 2))
    cov = np.diag([0.1 ** 2, 0.1 ** 2, 0.015 ** 2])
    assert policy.injection_cov(fused, cov) is cov  # never inflated: nothing to undo
    single = _fix(3, S, np.zeros(3))
    np.testing.assert_allclose(np.diag(policy.injection_cov(single, cov)), [0.1 ** 2, 0.1 ** 2, 0.03 ** 2])


def test_same_inputs_same_injected_particles():
    runs = []
    for _ in range(2):
        policy, amcl = _policy(tag_single_inflation_adaptive=True), _amcl()
        _drive(policy, amcl, 16, {}, rng=np.random.default_rng(3))
        runs.append(np.array(amcl.filter.poses))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.all(np.abs(geo.wrap_angle(runs[0][:, 2])) < np.pi)


def test_one_wrong_tag_in_a_right_map_keeps_its_inflation_from_its_first_fix():
    policy, amcl = _policy(tag_single_inflation_adaptive=True), _amcl()
    # eight tags in turn, tag 3 surveyed 0.5 m off; each visit two updates, two rounds
    scales = _drive(policy, amcl, 32, {3: 0.5}, n_tags=8)
    assert scales[-1] == 1.0  # the global median: most pairs agree
    logged = [(e["tags"], e["inject_scale"]) for e in policy.fixes_log]
    # tag 3's second visit (updates 20, 21) comes after the global scale narrowed: still 4
    assert scales[19] == 1.0
    assert [s for tags, s in logged if tags == [3]] == [4.0] * 4
    assert [s for tags, s in logged[16:] if tags == [6]] == [1.0] * 2  # a right tag: narrow
    assert policy.inject_scale() == 1.0 and policy.inject_scale(3) == 4.0
    fix = _fix(3, 20 * S, np.array([3.5, 2.0, 0.0]))
    np.testing.assert_allclose(policy.injection_cov(fix, RAW * 4.0), RAW * 4.0)


# ---------------------------------------------------------------- the scale logged is the one used


def test_a_frame_with_two_sightings_of_one_id_is_not_single_and_logs_the_scale_used():
    # two sightings of tag 5 in one frame (a false id can make one): fixes.py fuses them and
    # does not inflate them (two sightings), so the injection must not rescale them either
    policy, amcl = _policy(tag_single_inflation_adaptive=True), _amcl()
    _drive(policy, amcl, 24, {1: 0.15, 2: -0.1, 3: 0.12, 4: -0.15})  # a wrong map: scale 4
    assert policy.inject_scale() == 4.0
    covs = _capture_injections(policy)
    fused = TagFix(tag_id=-1, stamp_ns=20 * S, pose=np.array([3.0, 2.0, 0.0]), cov=RAW / 2,
                   distance_m=2.0, reprojection_error_px=0.3, ambiguous=False, decision_margin=50.0,
                   tag_ids=(5, 5))
    cov = RAW / 2
    policy.apply(amcl, 20 * S, np.zeros(3), [(fused, fused.pose, cov)], LazyEstimate(amcl))
    assert covs == [cov] and covs[0] is cov
    assert policy.fixes_log[-1]["tags"] == [5]
    assert policy.fixes_log[-1]["inject_scale"] == 1.0  # what was applied, not tag 5's 4


def test_weight_mode_never_injects_so_the_option_changes_nothing():
    # a kidnapped filter: the fixes are rejected, then relocalise it (weight mode: re-initialise)
    runs = []
    for adaptive in (False, True):
        policy = _policy(tag_update="weight", tag_single_inflation_adaptive=adaptive)
        amcl = _amcl()
        policy.lost.start(0)
        _drive(policy, amcl, 12, {})
        amcl.initialize_gaussian([5.0, 2.0, 0.0], np.diag([0.01, 0.01, 0.002]))
        _drive(policy, amcl, 12, {})
        runs.append((policy.fixes_log, np.array(amcl.filter.poses), dict(policy.counters.counts)))
    assert runs[1][2].get("fixes_reinit", 0) >= 1 and runs[1][2].get("fixes_rejected", 0) >= 1
    assert runs[0][0] == runs[1][0]  # no inject_scale key: weight mode injects nothing
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert runs[0][2] == runs[1][2]


def test_hybrid_injects_the_adaptive_width_when_lost_and_gates_and_weights_with_the_fixed_one(
        monkeypatch):
    import tagloc_cli.fusion.policy as policy_mod

    policy, amcl = _policy(tag_update="hybrid", tag_single_inflation_adaptive=True), _amcl()
    weighted: list[np.ndarray] = []
    orig_ll = policy_mod.fix_log_likelihood
    monkeypatch.setattr(policy_mod, "fix_log_likelihood",
                        lambda poses, pose, cov: (weighted.append(cov), orig_ll(poses, pose, cov))[1])
    gated: list[np.ndarray] = []
    orig_decide = policy.decide
    policy.decide = lambda amcl_, t, ids, pose, cov, *a: (  # type: ignore[method-assign]
        gated.append(cov), orig_decide(amcl_, t, ids, pose, cov, *a))[1]
    covs = _capture_injections(policy)
    policy.lost.start(0)  # a given initial pose (the run's first update does this)
    _drive(policy, amcl, 24, {})  # a consistent map, all accepted: the scale narrows to 1
    assert policy.inject_scale() == 1.0 and covs == []
    assert all("inject_scale" not in e for e in policy.fixes_log)  # nothing injected
    # the filter kidnapped 2 m away: the (consistent) fixes are rejected until they relocalise it
    amcl.initialize_gaussian([5.0, 2.0, 0.0], np.diag([0.01, 0.01, 0.002]))
    _drive(policy, amcl, 8, {})
    lost = [e for e in policy.fixes_log if e["action"] == "lost"]
    assert len(lost) == len(covs) >= 1
    assert all(e["inject_scale"] == 1.0 for e in lost)
    assert all("inject_scale" not in e for e in policy.fixes_log if e["action"] != "lost")
    for c in covs:  # the propagated covariance, not the x4 inflated one the gate saw
        np.testing.assert_allclose(c, RAW)
    assert len(gated) == 32 and len(weighted) >= 24
    for c in gated + weighted:  # what fixes.py hands over, unchanged
        np.testing.assert_array_equal(c, RAW * 4.0)


# ---------------------------------------------------------------- pairs, clip, degenerate inputs


def _alternate(policy: UpdatePolicy, amcl: Amcl, n: int, dt_ns: int) -> None:
    """``n`` single-tag fixes of tags 1 and 2 in turn, ``dt_ns`` apart, all at the true pose."""
    for k in range(n):
        t = S + k * dt_ns
        pose = np.array([3.0, 2.0, 0.0])
        policy.apply(amcl, t, np.zeros(3), [(_fix(1 + k % 2, t, pose), pose, RAW * 4.0)],
                     LazyEstimate(amcl))


def test_fixes_more_than_three_seconds_apart_make_no_pair():
    near, amcl = _policy(tag_single_inflation_adaptive=True), _amcl()
    _alternate(near, amcl, 12, 3 * S)  # the horizon itself: paired
    assert near.inject_scale() == 1.0
    far, amcl = _policy(tag_single_inflation_adaptive=True), _amcl()
    _alternate(far, amcl, 12, 3 * S + 1)
    assert far.inject_scale() == 4.0  # no pair, the fixed inflation
    assert all(e["inject_scale"] == 4.0 for e in far.fixes_log)


def test_the_scale_is_clipped_at_the_configured_inflation_and_at_one():
    # two tags 0.12 m apart: unclipped scale 1.22 (test above); a smaller inflation caps it
    policy, amcl = _policy(tag_single_inflation_adaptive=True, tag_single_inflation=1.1), _amcl()
    scales = _drive(policy, amcl, 40, {1: 0.06, 2: -0.06}, n_tags=2)
    assert scales[-1] == 1.1
    policy, amcl = _policy(tag_single_inflation_adaptive=True, tag_single_inflation=2.0), _amcl()
    scales = _drive(policy, amcl, 40, {1: 0.06, 2: -0.06}, n_tags=2)
    assert 1.1 < scales[-1] < 1.4  # interior: not clipped by the larger inflation
    policy, amcl = _policy(tag_single_inflation_adaptive=True), _amcl()
    scales = _drive(policy, amcl, 24, {})
    assert min(scales) == 1.0  # the pairs' scale is about 0.001 here: never narrower than 1


def test_an_inflation_below_one_is_kept_as_it_is():
    # tag_single_inflation 0.5 narrows single-tag fixes; the adaptive range [1, 0.5] is empty,
    # so the option must not widen them to 1
    policy, amcl = _policy(tag_single_inflation_adaptive=True, tag_single_inflation=0.5), _amcl()
    scales = _drive(policy, amcl, 24, {})
    assert scales == [0.5] * 24
    fix, cov = _fix(1, 30 * S, np.array([3.0, 2.0, 0.0])), RAW * 0.5
    assert policy.injection_cov(fix, cov) is cov


def test_a_fix_without_yaw_variance_and_no_floors_makes_no_pair_and_no_crash():
    # pose-only recorded detections may carry a zero rotation block; with the yaw floor at 0
    # the pair's metric is singular
    policy = _policy(tag_single_inflation_adaptive=True, tag_min_sigma_yaw_rad=0.0)
    amcl = _amcl()
    flat = np.diag([0.05 ** 2, 0.08 ** 2, 0.0])
    for k in range(12):
        t = int((1 + 0.5 * k) * S)
        pose = np.array([3.0, 2.0, 0.0])
        fix = TagFix(tag_id=1 + k % 2, stamp_ns=t, pose=pose, cov=flat.copy(), distance_m=2.0,
                     reprojection_error_px=0.3, ambiguous=False, decision_margin=50.0)
        policy.apply(amcl, t, np.zeros(3), [(fix, pose, flat * 4.0)], LazyEstimate(amcl))
    assert policy.counters.counts["fixes_injected"] == 12
    assert policy.inject_scale() == 4.0  # no pair could be measured
    assert np.all(np.isfinite(amcl.filter.poses))


def test_the_lost_test_skips_a_pair_whose_metric_is_singular():
    # the same zero-yaw-variance fixes with the option off: hybrid's lost test pairs its rejected
    # fixes in the same metric; a singular one is no evidence (it raised LinAlgError before)
    from tagloc_cli.fusion.lost import LostTest
    from tagloc_cli.fusion.params import FusionParams

    test = LostTest(FusionParams.from_mapping({"tag_min_sigma_yaw_rad": 0.0}))
    flat = np.diag([0.05 ** 2, 0.08 ** 2, 0.0])
    pose = np.array([3.0, 2.0, 0.0])
    got = [test.by_tags(int((1 + 0.5 * k) * S), frozenset({1 + k % 2}), pose, flat, np.zeros(3))
           for k in range(4)]
    assert got == [False] * 4  # no pair measured: no agreement, so not lost
