"""The survey's pieces on synthetic data: rotation mean, robust aggregate, joint refinement,
wall snapping, pose interpolation."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from tagloc_cli import geometry as geo
from tagloc_cli.errors import ParamError
from tagloc_cli.maps import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from tagloc_cli.tagmap import wall_tag_orientation
from tagloc_cli.tags.pose import so3_exp, tag_object_points
from tagloc_cli.tags.survey.aggregate import aggregate_sightings, chordal_mean_rotation, facing_yaw
from tagloc_cli.tags.survey.api import parse_tag_sizes
from tagloc_cli.tags.survey.poses import RobotPoses, interpolate_planar
from tagloc_cli.tags.survey.refine import refine_tag_pose
from tagloc_cli.tags.survey.sightings import Sighting
from tagloc_cli.tags.survey.snap import snap_to_wall

K = np.array([[400.0, 0.0, 319.5], [0.0, 400.0, 239.5], [0.0, 0.0, 1.0]])
SIZE = 0.2


def wall_tag(x: float, y: float, z: float, normal_yaw: float) -> np.ndarray:
    return geo.se3_from_tq(np.array([x, y, z]), wall_tag_orientation(normal_yaw))


def camera_facing(T_map_tag: np.ndarray, distance: float, side: float) -> np.ndarray:
    """T_map_cam of an optical camera ``distance`` in front of the tag, ``side`` to its right,
    looking at it."""
    face = -T_map_tag[:3, 2]
    centre = T_map_tag[:3, 3]
    right = np.cross(face, [0.0, 0.0, 1.0])
    c = centre + distance * face + side * right
    z = centre - c
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, -1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return geo.se3_from_rt(np.column_stack([x, y, z]), c)


def project(T_map_cam: np.ndarray, T_map_tag: np.ndarray) -> np.ndarray:
    T = geo.se3_inverse(T_map_cam) @ T_map_tag
    pc = tag_object_points(SIZE) @ T[:3, :3].T + T[:3, 3]
    uv = pc[:, :2] / pc[:, 2:3]
    return uv * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]


def sighting(T_map_tag: np.ndarray, T_map_cam: np.ndarray, corners: np.ndarray | None = None,
             *, reproj: float = 0.1, ambiguous: bool = False,
             alt: np.ndarray | None = None, var_p: float = 1.0) -> Sighting:
    T_cam_tag = geo.se3_inverse(T_map_cam) @ T_map_tag
    return Sighting(
        tag_id=4, stamp_ns=0, size_m=SIZE, T_map_cam=T_map_cam, T_map_tag=T_map_tag,
        alt_T_map_tag=T_map_tag if alt is None else alt, ambiguous=ambiguous,
        reprojection_error_px=reproj, distance_m=float(np.linalg.norm(T_cam_tag[:3, 3])),
        K=K, corners_ideal_px=project(T_map_cam, T_map_tag) if corners is None else corners,
        var_position_m2=var_p, var_rotation_rad2=var_p,
    )


def perturbed(T: np.ndarray, dt: np.ndarray, dr: np.ndarray) -> np.ndarray:
    out = T.copy()
    out[:3, :3] = so3_exp(dr) @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + dt
    return out


def errors(T: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    return (float(np.linalg.norm(T[:3, 3] - T_ref[:3, 3])),
            float(geo.rotation_angle(T[:3, :3].T @ T_ref[:3, :3])))


# --------------------------------------------------------------------------- rotation mean


def test_chordal_mean_of_symmetric_perturbations_is_the_centre() -> None:
    R0 = so3_exp(np.array([0.3, -0.2, 1.1]))
    axes = np.eye(3)
    rs = [so3_exp(s * 0.2 * a) @ R0 for a in axes for s in (-1.0, 1.0)]
    R = chordal_mean_rotation(np.stack(rs))
    assert float(geo.rotation_angle(R.T @ R0)) < 1e-9
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_chordal_mean_weights_pull_towards_the_heavy_rotation() -> None:
    Ra, Rb = np.eye(3), so3_exp(np.array([0.0, 0.0, 0.4]))
    R = chordal_mean_rotation(np.stack([Ra, Rb]), np.array([3.0, 1.0]))
    yaw = float(geo.yaw_from_matrix(R))
    assert 0.0 < yaw < 0.2  # nearer a than b


# --------------------------------------------------------------------------- aggregate


def test_aggregate_rejects_outliers_and_bad_reprojection() -> None:
    rng = np.random.default_rng(3)
    truth = wall_tag(2.0, 1.0, 0.6, -np.pi / 2)
    ss = []
    for k in range(12):
        cam = camera_facing(truth, 1.5, -0.6 + 0.1 * k)
        T = perturbed(truth, rng.normal(0, 0.003, 3), rng.normal(0, 0.004, 3))
        ss.append(sighting(T, cam))
    cam = camera_facing(truth, 1.5, 0.0)
    ss.append(sighting(perturbed(truth, np.array([0.4, 0.0, 0.0]), np.zeros(3)), cam))
    ss.append(sighting(perturbed(truth, np.zeros(3), np.array([0.0, 0.5, 0.0])), cam))
    ss.append(sighting(perturbed(truth, np.array([0.0, 0.9, 0.0]), np.zeros(3)), cam,
                       reproj=5.0))
    est, kept = aggregate_sightings(ss)
    assert est.n_sightings == 15
    assert est.n_rejected_reprojection == 1
    assert est.n_rejected_outlier == 2
    assert est.n_used == len(kept) == 12
    dp, dr = errors(est.T_map_tag, truth)
    assert dp < 0.004 and dr < 0.005
    assert 0.001 < est.std_position_m < 0.01
    assert est.mean_distance_m == pytest.approx(np.mean([s.distance_m for s in kept]))
    assert float(facing_yaw(est.T_map_tag[:3, :3])) == pytest.approx(-np.pi / 2, abs=0.01)


def test_ambiguous_sightings_take_the_consistent_solution() -> None:
    truth = wall_tag(0.0, 2.0, 0.5, -np.pi / 2)
    flipped = perturbed(truth, np.array([0.0, 0.01, 0.0]), np.array([0.0, 0.0, 0.6]))
    ss = [sighting(truth, camera_facing(truth, 2.0, 0.1 * k)) for k in range(4)]
    # PnP picked the wrong one of the two IPPE solutions; the right one is the alternative.
    ss += [sighting(flipped, camera_facing(truth, 4.0, 0.0), ambiguous=True, alt=truth)
           for _ in range(3)]
    est, _kept = aggregate_sightings(ss)
    assert est.n_ambiguous_flipped == 3
    assert est.n_used == 7
    dp, dr = errors(est.T_map_tag, truth)
    assert dp < 1e-9 and dr < 1e-9


def test_weights_favour_precise_sightings() -> None:
    truth = wall_tag(0.0, 0.0, 0.5, 0.0)
    cam = camera_facing(truth, 2.0, 0.0)
    near = [sighting(truth, cam, var_p=1e-6) for _ in range(3)]
    far = [sighting(perturbed(truth, np.array([0.02, 0.0, 0.0]), np.zeros(3)), cam, var_p=1e-4)
           for _ in range(3)]
    est, _ = aggregate_sightings(near + far)
    assert est.T_map_tag[0, 3] == pytest.approx(0.02 * 0.01 / 1.01, rel=1e-6)


# --------------------------------------------------------------------------- refinement


def test_joint_refinement_beats_the_average_on_noisy_corners() -> None:
    rng = np.random.default_rng(7)
    truth = wall_tag(3.0, 1.0, 0.7, -np.pi / 2)
    ss = []
    for k in range(10):
        cam = camera_facing(truth, 1.0 + 0.5 * k, 0.3 * (k % 3 - 1))
        corners = project(cam, truth) + rng.normal(0.0, 0.3, (4, 2))
        ss.append(sighting(truth, cam, corners))
    start = perturbed(truth, np.array([0.03, -0.02, 0.01]), np.array([0.02, -0.03, 0.01]))
    r = refine_tag_pose(start, ss)
    dp, dr = errors(r.T_map_tag, truth)
    dp0, dr0 = errors(start, truth)
    assert dp < 0.003 and dp < dp0 / 10
    assert dr < math.radians(0.5) and dr < dr0 / 5
    assert r.rms_px < r.rms_before_px
    assert 0.1 < r.rms_px < 0.5  # the corner noise (0.3 px per axis ~ 0.42 px per corner)
    # the predicted uncertainty is of the size of the actual error
    assert float(np.sqrt(np.trace(r.cov[:3, :3]))) < 0.01
    # deterministic
    r2 = refine_tag_pose(start, ss)
    np.testing.assert_array_equal(r.T_map_tag, r2.T_map_tag)


def test_refinement_shrugs_off_one_bad_sighting() -> None:
    truth = wall_tag(0.0, 0.0, 0.5, np.pi)
    ss = [sighting(truth, camera_facing(truth, 1.5, 0.2 * k - 0.4)) for k in range(5)]
    bad = project(camera_facing(truth, 1.5, 0.0), truth) + 6.0  # 6 px off in x and y
    ss.append(sighting(truth, camera_facing(truth, 1.5, 0.0), bad))
    r = refine_tag_pose(perturbed(truth, np.array([0.01, 0.0, 0.0]), np.zeros(3)), ss)
    dp, dr = errors(r.T_map_tag, truth)
    assert dp < 0.004 and dr < math.radians(0.5)


# --------------------------------------------------------------------------- snapping


def make_map(resolution: float, size: int,
             occupied_fn: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> OccupancyMap:
    origin = np.array([-size * resolution / 2, -size * resolution / 2, 0.0])
    grid = np.full((size, size), UNKNOWN, dtype=np.int8)
    rows, cols = np.mgrid[0:size, 0:size]
    x = origin[0] + (cols + 0.5) * resolution
    y = origin[1] + (rows + 0.5) * resolution
    occ = occupied_fn(x, y)
    grid[~occ] = FREE
    grid[occ] = OCCUPIED
    return OccupancyMap(grid, resolution, origin)


def test_snap_onto_straight_wall_with_orientation() -> None:
    # Wall surface x = 1.0 facing -x (occupied for x > 1.0); resolution 5 cm.
    m = make_map(0.05, 80, lambda x, y: x > 1.0)
    T = wall_tag(0.93, 0.2, 0.6, np.pi)
    T = perturbed(T, np.zeros(3), np.array([0.0, 0.0, math.radians(4.0)]))  # 4 deg off
    snap = snap_to_wall(T, m)
    assert snap is not None
    assert snap.wall_direction_known
    assert snap.correction_m == pytest.approx(0.07, abs=0.005)  # along the tilted normal
    assert snap.T_map_tag[0, 3] == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(-snap.T_map_tag[:3, 2], [-1.0, 0.0, 0.0], atol=1e-9)
    assert snap.angle_rad == pytest.approx(math.radians(4.0), abs=1e-6)
    assert snap.T_map_tag[2, 3] == pytest.approx(0.6)
    # a tag behind the wall surface is pulled out to it
    back = snap_to_wall(wall_tag(1.06, 0.2, 0.6, np.pi), m)
    assert back is not None and back.correction_m == pytest.approx(-0.06, abs=1e-6)


def test_snap_onto_a_diagonal_wall_fits_the_line() -> None:
    # Wall along the line x + y = 1 (occupied beyond), facing (-1, -1)/sqrt2, 2 cm cells.
    m = make_map(0.02, 200, lambda x, y: x + y > 1.0)
    yaw = -3 * np.pi / 4
    p = np.array([0.5, 0.5]) - 0.05 * np.array([math.cos(yaw + np.pi), math.sin(yaw + np.pi)])
    T = perturbed(wall_tag(p[0], p[1], 0.5, yaw), np.zeros(3), np.array([0, 0, 0.05]))
    snap = snap_to_wall(T, m)
    assert snap is not None and snap.wall_direction_known
    xy = snap.T_map_tag[:2, 3]
    assert abs(xy.sum() - 1.0) / math.sqrt(2) < 0.01  # on the wall line within half a cell
    assert float(facing_yaw(snap.T_map_tag[:3, :3])) == pytest.approx(yaw, abs=math.radians(1))


def test_snap_in_an_inside_corner_uses_the_wall_the_tag_faces_out_of() -> None:
    # The other wall of the corner borders free space sideways, not along the tag's normal.
    m = make_map(0.05, 80, lambda x, y: (x > 1.0) | (y > 1.0))
    T = perturbed(wall_tag(0.95, 0.9, 0.5, np.pi), np.zeros(3), np.array([0, 0, 0.05]))
    snap = snap_to_wall(T, m, fit_radius_m=0.4)
    assert snap is not None and snap.wall_direction_known
    np.testing.assert_allclose(-snap.T_map_tag[:3, 2], [-1.0, 0.0, 0.0], atol=1e-9)


def test_snap_on_a_round_pillar_keeps_orientation_and_no_wall_is_none() -> None:
    m = make_map(0.02, 200, lambda x, y: (x - 1.15) ** 2 + y**2 < 0.15**2)
    T = perturbed(wall_tag(0.97, 0.0, 0.5, np.pi), np.zeros(3), np.array([0, 0, 0.05]))
    snap = snap_to_wall(T, m)
    assert snap is not None
    assert not snap.wall_direction_known
    np.testing.assert_allclose(snap.T_map_tag[:3, :3], T[:3, :3])
    assert snap.T_map_tag[0, 3] == pytest.approx(1.0, abs=0.02)
    empty = make_map(0.05, 40, lambda x, y: np.zeros_like(x, dtype=bool))
    assert snap_to_wall(wall_tag(0.0, 0.0, 0.5, 0.0), empty) is None
    flat = geo.se3_from_rt(np.eye(3), np.zeros(3))  # lying on the floor, facing up/down
    assert snap_to_wall(flat, m) is None


# --------------------------------------------------------------------------- poses


def test_interpolate_planar_wraps_yaw_and_respects_gaps() -> None:
    st = np.array([0, 100, 300, 1000], dtype=np.int64)
    poses = np.array([[0.0, 0.0, 3.0], [1.0, 2.0, -3.0], [2.0, 2.0, 0.0], [3.0, 2.0, 0.0]])
    ok, p = interpolate_planar(st, poses, np.array([50, 100, 200, 600, -5, 1001]), 250)
    assert ok.tolist() == [True, True, True, False, False, False]
    # 3.0 -> -3.0 the short way round through pi
    assert p[0, 2] == pytest.approx(geo.wrap_angle(3.0 + (2 * np.pi - 6.0) / 2))
    np.testing.assert_allclose(p[0, :2], [0.5, 1.0])
    np.testing.assert_allclose(p[2], [1.5, 2.0, float(geo.wrap_angle(-1.5))])
    assert np.all(np.isnan(p[~ok]))


def test_robot_poses_compose_correction_and_odometry() -> None:
    C = np.array([[1.0, -0.5, 0.3], [1.0, -0.5, 0.3]])
    odom_st = np.arange(0, 11, dtype=np.int64) * 100
    odom = np.column_stack([np.linspace(0, 1, 11), np.zeros(11), np.linspace(0, 0.5, 11)])
    rp = RobotPoses("run+odometry", "test", np.array([0, 1000], dtype=np.int64), C, 2**62,
                    odom_st, odom, 150)
    ok, p = rp.at(np.array([250, 1000, 1100], dtype=np.int64))
    assert ok.tolist() == [True, True, False]
    expect = geo.se2_compose(C[0], np.array([0.25, 0.0, 0.125]))
    np.testing.assert_allclose(p[0], expect, atol=1e-12)


def test_parse_tag_sizes() -> None:
    assert parse_tag_sizes("3=0.16, 7=0.25") == {3: 0.16, 7: 0.25}
    assert parse_tag_sizes(None) == {}
    for bad in ("3:0.2", "x=0.2", "3=-1", "3=nan"):
        with pytest.raises(ParamError, match="--tag-sizes item"):
            parse_tag_sizes(bad)
