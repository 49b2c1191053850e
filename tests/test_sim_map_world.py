"""A simulated world from files: map + tag map + route (the plan-tags check loop)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from tagloc_cli.errors import SimError
from tagloc_cli.maps import FREE, OCCUPIED, UNKNOWN, OccupancyMap, save_map
from tagloc_cli.planning.route import read_route
from tagloc_cli.planning.sensors import CameraGeometry, LaserGeometry, sensors_from_log
from tagloc_cli.sim.map_world import route_path, simplify, world_from_files
from tagloc_cli.tagmap import TagMap, TagPose, save_tagmap, wall_tag_orientation

RES = 0.05


def corridor(length: float = 8.0) -> OccupancyMap:
    """Free x 0..length, y -1..1; 0.2 m walls; unknown beyond; origin (-1, -2)."""
    cols, rows = round((length + 2) / RES), round(4 / RES)
    grid = np.full((rows, cols), UNKNOWN, np.int8)
    grid[16:64, 16:cols - 16] = OCCUPIED
    grid[20:60, 20:cols - 20] = FREE
    return OccupancyMap(grid, RES, np.array([-1.0, -2.0, 0.0]))


def test_simplify_keeps_the_corners_and_drops_the_collinear_points() -> None:
    xy = np.concatenate([np.column_stack([np.linspace(0, 5, 51), np.zeros(51)]),
                         np.column_stack([np.full(30, 5.0), np.linspace(0.1, 3, 30)])])
    np.testing.assert_allclose(simplify(xy, 0.02), [[0, 0], [5, 0], [5, 3]])


def test_route_path_follows_the_route_and_rounds_its_corners() -> None:
    xy = np.concatenate([np.column_stack([np.linspace(0, 5, 51), np.zeros(51)]),
                         np.column_stack([np.full(30, 5.0), np.linspace(0.1, 3, 30)])])
    poses = np.column_stack([xy, np.zeros(len(xy))])
    path = route_path(poses, radius_m=1.0)
    np.testing.assert_allclose(path.pose_at(0.0)[0], [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(path.pose_at(path.length_m)[0, :2], [5, 3], atol=1e-9)
    # A 90-degree corner rounded with r = 1 m: 2 m of straights replaced by a quarter circle.
    assert path.length_m == pytest.approx(8.0 - 2.0 + np.pi / 2, abs=1e-6)
    pts = path.pose_at(np.linspace(0, path.length_m, 200))[:, :2]
    # Every path point is on one of the route's two lines or inside the corner's arc region.
    off = np.minimum(np.abs(pts[:, 1]), np.abs(pts[:, 0] - 5.0))
    assert np.all((off < 1e-6) | ((pts[:, 0] > 4.0 - 1e-9) & (pts[:, 1] < 1.0 + 1e-9)))


def test_a_world_from_files_is_simulated_along_the_route_with_its_tags(tmp_path: Path) -> None:
    occ = corridor()
    mp = tmp_path / "c.yaml"
    save_map(occ, mp)
    tm = TagMap("tag36h11", 0.2, "map", {0: TagPose(0, 0.2, np.array([4.0, 1.0, 0.8]),
                                                    wall_tag_orientation(-np.pi / 2))})
    tags = tmp_path / "t.yaml"
    save_tagmap(tm, tags)
    route = tmp_path / "r.csv"
    route.write_text("x,y\n1,0\n6,0\n")
    out = tmp_path / "log.bag"
    res = CliRunner().invoke(app, ["simulate", "--map", str(mp), "--tags", str(tags), "--route",
                                   str(route), "--out", str(out), "--camera-rate", "2",
                                   "--speed", "1.0", "--laser-range", "4", "--gt-rate", "10",
                                   "--odom-rate", "10", "--laser-rate", "5"])
    assert res.exit_code == 0, res.stderr
    assert "world c" in res.stdout
    # The camera (30 deg to the left) sees the tag on the left wall while driving past.
    line = next(ln for ln in res.stdout.splitlines() if "stage route" in ln)
    seen = int(line.split(",")[1].split()[0])
    assert seen >= 1
    gt = read_route(out).poses
    assert np.abs(gt[:, 1]).max() < 1e-6
    assert gt[:, 0].min() == pytest.approx(1.0, abs=1e-6)
    assert gt[:, 0].max() == pytest.approx(6.0, abs=1e-3)
    # The same log as a route from its odometry (in the odom frame, which starts at the
    # route's start pose here only up to the odometry's own error).
    odo = read_route(out, "odometry")
    assert "odometry of log" in odo.source
    travelled = np.hypot(*np.diff(odo.poses[:, :2], axis=0).T).sum()
    assert travelled == pytest.approx(5.0, rel=0.05)
    # The plan reads the sensors' geometry from the log: the simulator's laser and camera.
    laser, cam = sensors_from_log(out, LaserGeometry(),
                                  CameraGeometry(width_px=1, hfov_deg=10.0, mount_yaw_deg=0.0))
    assert laser.range_max_m == pytest.approx(4.0)
    assert (laser.mount_x_m, laser.mount_y_m) == pytest.approx((0.2, 0.0))
    assert laser.angle_max_rad - laser.angle_min_rad == pytest.approx(np.radians(270), abs=1e-4)
    assert (cam.width_px, cam.height_px) == (640, 480)
    assert cam.hfov_deg == pytest.approx(80.0, abs=1e-6)
    assert (cam.mount_yaw_deg, cam.mount_pitch_deg) == pytest.approx((30.0, -5.0), abs=1e-6)
    assert cam.mount_z_m == pytest.approx(0.45)


def test_bad_world_inputs_are_one_line_errors(tmp_path: Path) -> None:
    occ = corridor()
    mp = tmp_path / "c.yaml"
    save_map(occ, mp)
    through = tmp_path / "wall.csv"
    through.write_text("x,y\n3,0\n3,3\n")

    def sim(*args: str) -> str:
        res = CliRunner().invoke(app, ["simulate", *args, "--out", str(tmp_path / "x.bag")])
        assert res.exit_code == 2, res.stderr
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1, res.stderr
        return lines[0]

    assert "crosses a wall" in sim("--map", str(mp), "--route", str(through))
    assert "--map needs --route" in sim("--map", str(mp))
    assert "need --map" in sim("corridor", "--route", str(through))
    assert "not several" in sim("corridor", "--map", str(mp), "--route", str(through))
    # The cheap checks come before the route is read: a bad option is the error, not the route.
    assert "--duration must be > 0" in sim("--map", str(mp), "--route", str(through),
                                           "--duration", "-1")
    (tmp_path / "x.bag").write_bytes(b"")
    assert "exists" in sim("--map", str(mp), "--route", str(through))
    turned = OccupancyMap(occ.grid, RES, np.array([-1.0, -2.0, 0.3]))
    with pytest.raises(SimError, match="origin yaw"):
        world_from_files(turned, None, np.array([[1.0, 0.0, 0.0], [5.0, 0.0, 0.0]]), "c")


def test_a_route_too_close_to_a_wall_is_refused_by_the_simulator(tmp_path: Path) -> None:
    mp = tmp_path / "c.yaml"
    save_map(corridor(), mp)
    route = tmp_path / "hug.csv"
    route.write_text("x,y\n1,0.9\n6,0.9\n")  # 0.1 m from the left wall: free, but no clearance
    res = CliRunner().invoke(app, ["simulate", "--map", str(mp), "--route", str(route), "--out",
                                   str(tmp_path / "x.bag"), "--camera-rate", "0"])
    assert res.exit_code == 2, res.stderr
    assert "keep the route 0.25 m from obstacles" in res.stderr
    assert not (tmp_path / "x.bag").exists()
