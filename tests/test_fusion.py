"""Tag fusion pieces: parameters, Gaussian helpers, the level-base tag pose, gating and the lost
logic, injection, and fused replays of a short simulated corridor log (unknown ids, corrupt
frames, missing CameraInfo / camera TF)."""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from tagloc_cli import geometry as geo
from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import LogError, ParamError
from tagloc_cli.fusion.fusion import TagFusion
from tagloc_cli.fusion.gaussian import (
    chi2_3_cdf,
    chi2_3_quantile,
    fix_log_likelihood,
    fuse_yaw_prior,
    mahalanobis2,
    sample_around,
)
from tagloc_cli.fusion.params import FusionParams
from tagloc_cli.logs import LogWriter, open_log
from tagloc_cli.maps import OccupancyMap
from tagloc_cli.mcl.amcl import Amcl
from tagloc_cli.mcl.params import AmclParams
from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay
from tagloc_cli.sim.camera import T_base_optical, intrinsics
from tagloc_cli.sim.config import CameraConfig, SimConfig
from tagloc_cli.sim.run import simulate, write_world_maps
from tagloc_cli.tagmap import TagMap, load_tagmap, save_tagmap, wall_tag_orientation
from tagloc_cli.tags.camera import CameraModel
from tagloc_cli.tags.detection import Detection, quad_center
from tagloc_cli.tags.level import level_tag_fixes
from tagloc_cli.tags.pose import estimate_tag_pose, tag_object_points

# --------------------------------------------------------------------------- parameters


def test_unknown_parameter_names_the_closest_one():
    with pytest.raises(ParamError, match="unknown tag-fusion parameter 'tag_gate_chi'; did you mean "
                                         "'tag_gate_chi2'"):
        FusionParams.from_mapping({"tag_gate_chi": 9.0})


@pytest.mark.parametrize("data, needle", [
    ({"tag_update": "blend"}, "tag_update: expected one of ['resample', 'weight', 'hybrid'], got 'blend'"),
    ({"tag_frames": "some"}, "tag_frames: expected one of"),
    ({"tag_resample_fraction": 0}, "tag_resample_fraction: expected a number in (0, 1], got 0.0"),
    ({"tag_sigma_px": -1}, "tag_sigma_px: expected a positive number, got -1.0"),
    ({"tag_gate_chi2": "inf"}, "tag_gate_chi2: expected a positive number, got inf"),
    ({"tag_confirm_s": -2}, "tag_confirm_s: expected a non-negative number, got -2.0"),
    ({"tag_lost_ratio": 1.5}, "tag_lost_ratio: expected a number in [0, 1], got 1.5"),
    ({"tag_lost_fixes": 0}, "tag_lost_fixes: expected at least 1, got 0"),
    ({"tag_lost_fixes": 2.5}, "tag_lost_fixes: expected int, got 2.5"),
    ({"tag_yaw_prior": "maybe"}, "tag_yaw_prior: expected bool, got 'maybe'"),
    ({"tag_level_sigma_rad": "x"}, "tag_level_sigma_rad: expected float, got 'x'"),
    ({"tag_detector": "magic"}, "tag_detector: expected one of ['apriltag', 'opencv'], got 'magic'"),
    ({"tag_quad_decimate": 0.5}, "tag_quad_decimate: expected a number >= 1, got 0.5"),
    ({"tag_decode_sharpening": -1}, "tag_decode_sharpening: expected a number in [0, 10]"),
    ({"tag_nthreads": 0}, "tag_nthreads: expected at least 1, got 0"),
    ({"tag_min_decision_margin": -3}, "tag_min_decision_margin: expected a non-negative number"),
])
def test_bad_parameter_values_are_named(data, needle):
    with pytest.raises(ParamError) as exc:
        FusionParams.from_mapping(data)
    assert needle in str(exc.value)


def test_the_official_detector_is_the_default_and_its_options_come_from_params():
    assert FusionParams().tag_detector == "apriltag"
    assert FusionParams().detector_options() == {"quad_decimate": 1.0, "refine_edges": True,
                                                 "decode_sharpening": 0.25, "nthreads": 1}
    p = FusionParams.from_mapping({"tag_quad_decimate": "2", "tag_refine_edges": "false",
                                   "tag_decode_sharpening": 0.5, "tag_nthreads": 2})
    assert p.detector_options() == {"quad_decimate": 2.0, "refine_edges": False,
                                    "decode_sharpening": 0.5, "nthreads": 2}
    d = p.to_dict()  # what run.json records
    assert (d["tag_detector"], d["tag_quad_decimate"], d["tag_refine_edges"]) == ("apriltag", 2.0, False)
    # The OpenCV backend takes none of the official library's options.
    assert FusionParams.from_mapping({"tag_detector": "opencv", "tag_nthreads": 2}).detector_options() == {}


def test_parameters_from_strings_get_their_types():
    p = FusionParams.from_mapping({"tag_update": "hybrid", "tag_yaw_prior": "off", "tag_lost_fixes": "4",
                                   "tag_gate_chi2": "11.34"})
    assert (p.tag_update, p.tag_yaw_prior, p.tag_lost_fixes, p.tag_gate_chi2) == ("hybrid", False, 4, 11.34)
    assert p.to_dict()["tag_lost_fixes"] == 4


# --------------------------------------------------------------------------- Gaussian pieces


def test_fix_log_likelihood_is_the_gaussian_exponent_with_wrapped_yaw():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3, 3))
    cov = a @ a.T + 0.1 * np.eye(3)
    fix = np.array([1.0, -2.0, math.pi - 0.05])
    poses = fix + rng.normal(0, 0.3, (50, 3))
    ll = fix_log_likelihood(poses, fix, cov)
    for p, v in zip(poses, ll, strict=True):
        d = p - fix
        d[2] = math.remainder(d[2], 2 * math.pi)
        assert v == pytest.approx(-0.5 * d @ np.linalg.solve(cov, d), rel=1e-10)
    # across +-pi: 0.1 rad apart, not 2 pi - 0.1
    across = np.array([[1.0, -2.0, -math.pi + 0.05]])
    assert fix_log_likelihood(across, fix, np.eye(3))[0] == pytest.approx(-0.5 * 0.1 ** 2)
    assert mahalanobis2(across[0], fix, np.diag([1.0, 1.0, 0.01])) == pytest.approx(1.0)


def test_fix_log_likelihood_has_the_bits_of_the_einsum_form():
    # the reference it replaced: -0.5 * einsum("ni,ij,nj->n", d, inv(cov), d), bit for bit
    # (zero residuals, wide and narrow covariances, one that is not positive definite; one and
    # two particles drawn on purpose: at one, a reduce over nine contiguous terms sums pairwise)
    rng = np.random.default_rng(7)
    for trial in range(260):
        n = (1, 2, 3)[trial % 3] if trial < 90 else int(rng.integers(1, 3000))
        fix = rng.normal(size=3)
        poses = fix + rng.normal(size=(n, 3)) * rng.uniform(0.01, 50.0)
        poses[:, 2] = rng.uniform(-10.0, 10.0, n)
        if trial % 5 == 0:
            poses[: n // 2] = fix
        a = rng.normal(size=(3, 3))
        cov = a @ a.T * rng.uniform(1e-6, 10.0) + 1e-4 * np.eye(3) if trial % 9 else a
        if trial % 7 == 0:
            poses = poses.astype(np.float32)  # residuals in the poses' dtype, as before
        d = np.empty_like(poses)
        d[:, :2] = poses[:, :2] - fix[:2]
        d[:, 2] = geo.wrap_angle(poses[:, 2] - fix[2])
        ref = -0.5 * np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d)
        assert fix_log_likelihood(poses, fix, cov).tobytes() == ref.tobytes()


def test_sample_around_has_the_fix_moments_and_is_seeded():
    fix = np.array([2.0, 3.0, math.pi - 0.02])
    cov = np.array([[0.04, 0.01, 0.002], [0.01, 0.09, -0.003], [0.002, -0.003, 0.0025]])
    s = sample_around(fix, cov, 40_000, np.random.default_rng(5))
    assert np.all(np.abs(s[:, 2]) <= math.pi)  # wrapped
    d = s - fix
    d[:, 2] = geo.wrap_angle(d[:, 2])
    se = np.sqrt(np.diag(cov) / len(s))
    assert np.all(np.abs(d.mean(axis=0)) < 5 * se)
    assert np.allclose(np.cov(d.T), cov, atol=0.05 * np.abs(cov).max())
    again = sample_around(fix, cov, 40_000, np.random.default_rng(5))
    assert s.tobytes() == again.tobytes()


def test_yaw_prior_is_the_gaussian_product_and_ignored_when_yaws_disagree():
    pose = np.array([1.0, 2.0, 0.30])
    # position strongly correlated with yaw (the azimuth around a tag), as a tag fix is
    cov = np.array([[0.010, 0.004, 0.006], [0.004, 0.004, 0.002], [0.006, 0.002, 0.004]])
    prior_yaw, prior_var = 0.25, 0.0004
    out, c, used = fuse_yaw_prior(pose, cov, prior_yaw, prior_var)
    assert used
    # information form: Λ = Σ⁻¹ + e3 e3ᵀ / v, η = Σ⁻¹ μ + e3 ψ / v
    info = np.linalg.inv(cov) + np.diag([0.0, 0.0, 1.0 / prior_var])
    eta = np.linalg.inv(cov) @ pose + np.array([0.0, 0.0, prior_yaw / prior_var])
    assert np.allclose(c, np.linalg.inv(info), atol=1e-12)
    assert np.allclose(out, np.linalg.solve(info, eta), atol=1e-12)
    assert c[2, 2] < prior_var and c[0, 0] < cov[0, 0]  # x follows yaw through the correlation
    # a yaw prior 0.3 rad away from a fix of std 0.063 rad: disagreement, fix unchanged
    out2, c2, used2 = fuse_yaw_prior(pose, cov, 0.0, prior_var)
    assert not used2 and np.array_equal(out2, pose) and np.array_equal(c2, cov)
    # wrapped: a prior at -pi + 0.01 agrees with a fix at pi - 0.01
    out3, _, used3 = fuse_yaw_prior(np.array([0.0, 0.0, math.pi - 0.01]), np.diag([1.0, 1.0, 0.01]),
                                    -math.pi + 0.01, 0.01)
    assert used3 and abs(abs(out3[2]) - math.pi) < 1e-9


def test_chi2_3_quantiles():
    assert chi2_3_quantile(0.999) == pytest.approx(16.266, abs=1e-3)
    assert chi2_3_quantile(0.5) == pytest.approx(2.366, abs=1e-3)
    for q in (0.1, 0.7, 0.97):
        assert chi2_3_cdf(chi2_3_quantile(q)) == pytest.approx(q, abs=1e-9)
    with pytest.raises(ValueError):
        chi2_3_quantile(1.0)


# --------------------------------------------------------------------------- level-base tag pose


def _synthetic_detection(tag_x_m: float, rng: np.random.Generator, k1: float = 0.0):
    """A 0.2 m tag on a wall 1 m to the left, seen by the simulator's camera from base (0, 0, 0)."""
    cc = CameraConfig()
    K = intrinsics(cc)
    cam = CameraModel(K, np.array([k1, 0.0, 0.0, 0.0, 0.0]), "plumb_bob", cc.width, cc.height)
    T_bc = T_base_optical(cc)
    T_mt = geo.se3_from_tq([tag_x_m, 1.0, 0.8], wall_tag_orientation(-math.pi / 2))
    T_ct = geo.se3_inverse(T_bc) @ T_mt
    pc = tag_object_points(0.2) @ T_ct[:3, :3].T + T_ct[:3, 3]
    # official pixel convention: camera pixel + 0.5
    px = cam.project(pc) + 0.5 + rng.normal(0.0, 0.15, (4, 2))
    return Detection(id=3, corners_px=px, center_px=quad_center(px)), cam, T_mt, T_bc


@pytest.mark.parametrize("tag_x_m, k1", [(2.5, 0.0), (3.0, 0.0), (2.5, -0.25)])
def test_level_prior_resolves_an_oblique_wall_tag_that_ippe_calls_ambiguous(tag_x_m, k1):
    det, cam, T_mt, T_bc = _synthetic_detection(tag_x_m, np.random.default_rng(3), k1)
    est = estimate_tag_pose(det, cam, 0.2)
    assert est.ambiguous  # pixels alone: the mirror solution fits about as well
    obs = level_tag_fixes(est, det, cam, T_mt, T_bc, 1.0, 0.03, 9.0, 123)
    assert not obs.ambiguous and obs.cost_gap > 9.0 and len(obs.candidates) == 1
    fix = obs.candidates[0]
    assert fix.stamp_ns == 123 and fix.tag_ids == (3,)
    assert np.hypot(fix.pose[0], fix.pose[1]) < 0.06 and abs(fix.pose[2]) < 0.02  # truth: 0, 0, 0
    assert abs(fix.tilt_rad) < 0.05
    # without the prior the two solutions stay ambiguous and both are offered
    flat = level_tag_fixes(est, det, cam, T_mt, T_bc, 1.0, 0.0, 9.0, 123)
    assert flat.ambiguous and flat.cost_gap < 9.0 and len(flat.candidates) == 2
    wrong = flat.candidates[1]
    assert wrong.tilt_rad > 0.05  # the mirror solution tilts the robot


@pytest.mark.parametrize("sigma_tilt", [0.03, 0.0])
def test_level_problem_jacobian_is_the_central_difference_one(sigma_tilt):
    from tagloc_cli.tags.level import LevelTagProblem, _corner_whitening

    det, cam, T_mt, T_bc = _synthetic_detection(2.5, np.random.default_rng(4), -0.25)
    est = estimate_tag_pose(det, cam, 0.2)
    corners = np.asarray(det.corners_px) - 0.5
    problem = LevelTagProblem(cam.K, cam.undistort_points(corners), tag_object_points(0.2),
                              _corner_whitening(cam, corners, 1.0), T_mt, T_bc, sigma_tilt)
    for T in (est.T_cam_tag, est.alt_T_cam_tag):
        R, t = T[:3, :3], T[:3, 3]
        J, Jn = problem.jacobian(R, t), problem.numeric_jacobian(R, t)
        assert J.shape == Jn.shape == (10 if sigma_tilt else 8, 6)
        np.testing.assert_allclose(J, Jn, rtol=0, atol=1e-6 * np.abs(Jn).max())
        assert np.abs(J[:, 3:]).max() > 1.0  # the rotation columns are not trivially zero


# --------------------------------------------------------------------------- gating and lost


def _room() -> OccupancyMap:
    g = np.zeros((80, 120), dtype=np.int8)
    g[:2, :] = g[-2:, :] = 100
    g[:, :2] = g[:, -2:] = 100
    return OccupancyMap(grid=g, resolution_m=0.05, origin=np.zeros(3))


def _fusion(update: str = "weight", **params: object) -> tuple[TagFusion, Amcl]:
    amcl = Amcl(AmclParams(), _room(), np.random.default_rng(0))
    amcl.initialize_gaussian([3.0, 2.0, 0.0], np.diag([0.01, 0.01, 0.002]))
    tm = TagMap(tags={})
    fusion = TagFusion(FusionParams.from_mapping({"tag_update": update, **params}), tm, None, None, None,
                       Counters(), "/camera/image")
    fusion.before_laser(amcl, 0, np.zeros(3))  # the first update: the initial pose vouches
    return fusion, amcl


COV = np.diag([0.05 ** 2, 0.05 ** 2, 0.02 ** 2])
S = 1_000_000_000


def test_gate_accepts_a_near_fix_and_rejects_a_far_one():
    fusion, amcl = _fusion()
    still = np.zeros(3)
    assert fusion.decide(amcl, 1 * S, {1}, np.array([3.05, 2.0, 0.01]), COV, still) == "accept"
    assert fusion.decide(amcl, 2 * S, {2}, np.array([4.5, 2.0, 0.0]), COV, still) == "reject"
    assert fusion.decide(amcl, 3 * S, {2}, np.array([3.0, 2.0, 0.6]), COV, still) == "reject"  # yaw
    assert fusion.counters.counts["fixes_rejected"] == 2


def test_consistent_rejected_fixes_make_the_filter_lost_after_tag_lost_s():
    fusion, amcl = _fusion(tag_lost_s=1.0, tag_lost_fixes=3, tag_confirm_s=10.0)
    far = np.array([5.0, 1.0, 0.0])
    still = np.zeros(3)
    # confirmed at t = 0 (initial pose); one tag id only, so not before tag_confirm_s
    out = [fusion.decide(amcl, int((11 + 0.5 * k) * S), {5}, far, COV, still) for k in range(4)]
    assert out == ["reject", "reject", "lost", "reject"]  # 3 fixes over 1.0 s; then the list restarts
    assert fusion.counters.counts["lost_by_tags"] == 1


def test_a_moving_robot_carries_rejected_fixes_by_odometry():
    fusion, amcl = _fusion(tag_lost_s=1.0, tag_lost_fixes=3, tag_confirm_s=0.0)
    out = []
    for k in range(3):  # the robot drives 0.5 m per fix along x; the fixes move with it
        odom = np.array([0.5 * k, 0.0, 0.0])
        out.append(fusion.decide(amcl, int((1 + 0.5 * k) * S), {5}, np.array([5.0 + 0.5 * k, 1.0, 0.0]),
                                 COV, odom))
    assert out == ["reject", "reject", "lost"]


def test_a_single_outlier_does_not_make_the_filter_lost():
    fusion, amcl = _fusion(tag_lost_s=1.0, tag_lost_fixes=3, tag_confirm_s=0.0)
    still = np.zeros(3)
    assert fusion.decide(amcl, 1 * S, {5}, np.array([5.0, 1.0, 0.0]), COV, still) == "reject"
    for k in range(6):  # good fixes meanwhile, then outliers elsewhere each time
        assert fusion.decide(amcl, int((2 + k) * S), {6}, np.array([3.0, 2.0, 0.0]), COV, still) == "accept"
    outliers = [np.array([5.0, 1.0, 0.0]), np.array([1.0, 3.0, 0.0]), np.array([3.0, 0.5, 1.0])]
    out = [fusion.decide(amcl, int((9 + 0.6 * k) * S), {7}, p, COV, still) for k, p in enumerate(outliers)]
    assert out == ["reject"] * 3
    assert "lost_by_tags" not in fusion.counters.counts


def test_one_tag_cannot_overrule_a_recent_confirmation_but_two_agreeing_tags_can():
    fusion, amcl = _fusion(tag_lost_s=1.0, tag_lost_fixes=3, tag_confirm_s=10.0)
    still = np.zeros(3)
    far = np.array([5.0, 1.0, 0.0])
    out = [fusion.decide(amcl, int((1 + 0.5 * k) * S), {5}, far, COV, still) for k in range(6)]
    assert out == ["reject"] * 6  # a misplaced tag 5, seen for 2.5 s, 1 s after a confirmation
    assert fusion.decide(amcl, int(4.5 * S), {6}, far + np.array([0.02, 0.0, 0.0]), COV, still) == "lost"


def test_tags_that_disagree_with_each_other_do_not_make_the_filter_lost():
    fusion, amcl = _fusion(tag_lost_s=1.0, tag_lost_fixes=3, tag_confirm_s=5.0)
    still = np.zeros(3)
    # two swapped ids: tag 3 says 3 m ahead, tag 4 says 3 m behind; long after the confirmation
    out = [fusion.decide(amcl, int((10 + 0.5 * k) * S), {3}, np.array([6.0, 2.0, 0.0]), COV, still)
           for k in range(2)]
    out += [fusion.decide(amcl, int((12 + 0.5 * k) * S), {4}, np.array([0.5, 2.0, 0.0]), COV, still)
            for k in range(5)]
    assert out == ["reject"] * 7


def test_a_global_start_takes_the_first_fix_as_a_relocalisation():
    amcl = Amcl(AmclParams(), _room(), np.random.default_rng(0))
    amcl.initialize_global()
    fusion = TagFusion(FusionParams.from_mapping({"tag_update": "weight"}), TagMap(tags={}), None, None,
                       None, Counters(), "/camera/image", global_start=True)
    fusion.before_laser(amcl, 0, np.zeros(3))
    assert fusion.decide(amcl, S, {1}, np.array([3.0, 2.0, 0.5]), COV, np.zeros(3)) == "lost"
    fusion.reinit(amcl, np.array([3.0, 2.0, 0.5]), COV)
    est = amcl.estimate()
    assert np.allclose(est.pose, [3.0, 2.0, 0.5], atol=0.02)


def test_the_adaptive_gate_tightens_to_the_innovations_seen():
    fusion, amcl = _fusion()
    still = np.zeros(3)
    assert fusion.gate_scale() == 1.0
    # a 0.4 m error passes the 99.9 % gate of a filter this uncertain ...
    est = amcl.estimate()
    off = np.array([3.4, 2.0, 0.0])
    assert mahalanobis2(off, est.pose, est.cluster_cov + COV) < fusion.p.tag_gate_chi2
    for k in range(12):  # ... but accepted fixes have been far closer than the filter predicts
        assert fusion.decide(amcl, int((1 + k) * S), {1}, est.pose + np.array([0.005, -0.004, 0.001]), COV,
                             still, est) == "accept"
    assert fusion.gate_scale() < 0.05
    assert fusion.decide(amcl, 20 * S, {2}, off, COV, still, est) == "reject"
    off_fusion, _ = _fusion(tag_gate_adaptive=False)
    for k in range(12):
        off_fusion.decide(amcl, int((1 + k) * S), {1}, est.pose + np.array([0.005, -0.004, 0.001]), COV, still, est)
    assert off_fusion.gate_scale() == 1.0
    assert off_fusion.decide(amcl, 20 * S, {2}, off, COV, still, est) == "accept"


def test_injection_resets_recovery_and_draws_around_the_fix():
    fusion, amcl = _fusion("resample", tag_resample_fraction=0.1)
    f = amcl.filter
    f.log_w_slow, f.log_w_fast = -3.0, -2.5
    n = f.n
    fix = np.array([4.0, 2.5, 0.0])
    fusion.inject(amcl, fix, COV)
    assert f.log_w_slow == -math.inf and f.log_w_fast == -math.inf
    assert f.n == n
    near = np.hypot(f.poses[:, 0] - 4.0, f.poses[:, 1] - 2.5) < 0.3
    assert int(near.sum()) == round(0.1 * n)
    assert fusion.counters.counts["fixes_injected"] == 1


# --------------------------------------------------------------------------- fused replays


@pytest.fixture(scope="module")
def corridor(tmp_path_factory):
    """20 s of the corridor world (camera at 5 Hz, ROS1), its map and tag map."""
    d = tmp_path_factory.mktemp("fusion")
    cfg = SimConfig(world="corridor", seed=7, format="ros1", speed_mps=0.6, duration_s=20.0)
    cfg.laser.range_max_m = 5.0
    cfg.camera.rate_hz = 5.0
    simulate(cfg, d / "log.bag")
    write_world_maps("corridor", d)
    return d


def _copy_log(src: Path, dst: Path, edit) -> None:
    """Rewrite a ROS1 log message by message; ``edit(topic, msg, index)`` returns a message or None."""
    with open_log(src) as r:
        infos = dict(r.topics)
        seen: dict[str, int] = {}
        with LogWriter(dst, "ros1") as w:
            added: set[str] = set()
            for topic, t_ns, msg in r.messages():
                k = seen.get(topic, 0)
                seen[topic] = k + 1
                out = edit(topic, msg, k)
                if out is None:
                    continue
                if topic not in added:
                    w.add_topic(topic, infos[topic].msgtype, latching=topic == "/tf_static")
                    added.add(topic)
                w.write(topic, t_ns, out)


def _config(d: Path, log: Path | None = None, **kw) -> ReplayConfig:
    fusion = kw.pop("fusion", {})
    return ReplayConfig(log or d / "log.bag", d / "corridor.yaml", mode="fused",
                        tags_path=kw.pop("tags", d / "corridor_tags.yaml"), seed=1,
                        initial=InitialPose.parse(None), fusion=fusion, **kw)


def test_fused_replay_uses_the_tags_and_is_seeded(corridor):
    a = run_replay(_config(corridor, fusion={"tag_update": "resample"}))
    b = run_replay(_config(corridor, fusion={"tag_update": "resample"}))
    assert a.poses().tobytes() == b.poses().tobytes()
    assert a.counters.counts["fixes_injected"] >= 10
    assert a.counters.counts.get("detections_ambiguous", 0) == 0
    w = run_replay(_config(corridor, fusion={"tag_update": "weight"}))
    st = w.fusion_stats
    assert st["fixes_accepted"] >= 10 and st["lost"] == 0
    assert {f["action"] for f in st["fix_log"]} <= {"accept", "reject"}


def test_unknown_tag_ids_are_counted_and_listed(corridor, tmp_path):
    tm = load_tagmap(corridor / "corridor_tags.yaml")
    partial = copy.deepcopy(tm)
    del partial.tags[0], partial.tags[1]
    save_tagmap(partial, tmp_path / "partial.yaml")
    r = run_replay(_config(corridor, tags=tmp_path / "partial.yaml", fusion={"tag_frames": "all"}))
    unknown = r.fusion_stats["unknown_tag_ids"]
    assert set(unknown) == {"0", "1"}
    assert sum(unknown.values()) == r.counters.counts["detections_unknown_id"] > 0


def test_corrupt_frames_are_skipped_and_counted(corridor, tmp_path):
    bad = tmp_path / "corrupt.bag"
    n_bad = 0

    def edit(topic, msg, k):
        nonlocal n_bad
        if topic.endswith("/compressed") and k % 3 == 1:
            n_bad += 1
            return dataclasses.replace(msg, data=np.frombuffer(b"not a jpeg at all", dtype=np.uint8))
        return msg

    _copy_log(corridor / "log.bag", bad, edit)
    r = run_replay(_config(corridor, log=bad, fusion={"tag_frames": "all"}))
    assert n_bad > 10
    assert r.counters.counts["images_corrupt"] == n_bad
    assert r.fusion_stats["frames_detected"] == r.counters.counts["images"] - n_bad
    assert any("corrupt" in w for w in r.counters.warnings)
    assert r.fusion_stats["fixes_accepted"] > 0


def test_fused_mode_without_camera_info_refuses_unless_given_a_calibration(corridor, tmp_path):
    log = tmp_path / "no_info.bag"
    _copy_log(corridor / "log.bag", log, lambda topic, msg, k: None if topic.endswith("camera_info") else msg)
    with pytest.raises(LogError) as exc:
        run_replay(_config(corridor, log=log))
    msg = str(exc.value)
    assert "no CameraInfo" in msg and "--camera-info" in msg and "no_info.bag" in msg
    K = intrinsics(CameraConfig())
    calib = tmp_path / "camera.yaml"
    calib.write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: sim\ndistortion_model: plumb_bob\n"
        f"camera_matrix: {{rows: 3, cols: 3, data: {K.ravel().tolist()}}}\n"
        "distortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n")
    r = run_replay(_config(corridor, log=log, camera_info_path=calib))
    assert r.fusion_stats["fixes_accepted"] > 0


def test_fused_mode_without_camera_tf_refuses_unless_given_the_camera_frame(corridor, tmp_path):
    log = tmp_path / "renamed_tf.bag"
    names = {"camera_link": "cam_link", "camera_optical_frame": "cam_optical"}

    def edit(topic, msg, k):
        if topic != "/tf_static":
            return msg
        trs = []
        for tr in msg.transforms:
            h = dataclasses.replace(tr.header, frame_id=names.get(tr.header.frame_id, tr.header.frame_id))
            trs.append(dataclasses.replace(tr, header=h, child_frame_id=names.get(tr.child_frame_id,
                                                                                   tr.child_frame_id)))
        return dataclasses.replace(msg, transforms=trs)

    _copy_log(corridor / "log.bag", log, edit)
    with pytest.raises(LogError) as exc:
        run_replay(_config(corridor, log=log))
    msg = str(exc.value)
    assert "no TF from 'base_link' to the camera frame 'camera_optical_frame'" in msg
    assert "--camera-frame" in msg and "cam_optical" in msg  # the TF frames are listed
    r = run_replay(_config(corridor, log=log, camera_frame="cam_optical"))
    assert r.fusion_stats["fixes_accepted"] > 0
