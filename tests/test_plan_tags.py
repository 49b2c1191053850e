"""tagloc plan-tags: laser information, drift, wall candidates, visibility, the cover, the CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from tagloc_cli.errors import PlanError
from tagloc_cli.maps import FREE, OCCUPIED, UNKNOWN, OccupancyMap, save_map
from tagloc_cli.planning.candidates import Candidates, visibility, wall_candidates
from tagloc_cli.planning.cover import greedy_cover, stretches
from tagloc_cli.planning.information import (
    DriftModel,
    position_information,
    predict_drift,
    scan_information,
    weakest,
)
from tagloc_cli.planning.plan import PlanOptions, plan_tags
from tagloc_cli.planning.route import check_route, is_log, read_route, resample
from tagloc_cli.planning.sensors import CameraGeometry, LaserGeometry, TagSpec
from tagloc_cli.tagmap import load_tagmap

RES = 0.05


def box_map(rects_free: list[tuple[float, float, float, float]], extent: tuple[float, float, float, float],
            solid: list[tuple[float, float, float, float]] = ()) -> OccupancyMap:  # type: ignore[assignment]
    """Free rectangles with 0.2 m walls around them, unknown beyond (as sim.worlds does)."""
    x0, y0, x1, y1 = extent
    cols, rows = round((x1 - x0) / RES), round((y1 - y0) / RES)
    grid = np.full((rows, cols), UNKNOWN, np.int8)
    free = np.zeros((rows, cols), bool)

    def cells(r: tuple[float, float, float, float]) -> tuple[slice, slice]:
        return (slice(round((r[1] - y0) / RES), round((r[3] - y0) / RES)),
                slice(round((r[0] - x0) / RES), round((r[2] - x0) / RES)))

    for r in rects_free:
        free[cells(r)] = True
    k = 4
    grown = np.zeros_like(free)
    for dr in range(-k, k + 1):
        for dc in range(-k, k + 1):
            grown |= np.roll(np.roll(free, dr, 0), dc, 1)
    grid[grown] = OCCUPIED
    grid[free] = FREE
    for r in solid:
        grid[cells(r)] = OCCUPIED
    return OccupancyMap(grid, RES, np.array([x0, y0, 0.0]))


def corridor_map(length: float = 20.0) -> OccupancyMap:
    return box_map([(0.0, -1.0, length, 1.0)], (-1.0, -2.0, length + 1.0, 2.0))


def line_route(x0: float, x1: float, y: float = 0.0, step: float = 0.1) -> np.ndarray:
    x = np.arange(x0, x1 + 1e-9, step)
    return np.column_stack([x, np.full_like(x, y), np.zeros_like(x)])


SHORT_LASER = LaserGeometry(range_max_m=3.0, beams=90)


# ------------------------------------------------------------------ information and drift


def test_a_corridor_is_blind_along_its_axis_until_an_end_wall_is_in_range() -> None:
    occ = corridor_map()
    poses = np.array([[10.0, 0.0, 0.0], [18.5, 0.0, 0.0]])
    fisher = scan_information(occ, poses, SHORT_LASER)
    lam, direction = weakest(position_information(fisher))
    # Mid-corridor: both ends 10 m away, beyond the 3 m range: nothing along x.
    assert lam[0] == pytest.approx(0.0, abs=1e-9)
    assert abs(direction[0]) < 1e-6
    assert fisher[0, 1, 1] > 100.0  # the side walls fix y
    # 1.5 m from the end wall (1.3 m from the laser): beams hit it, x is observed.
    assert lam[1] > 50.0


def test_drift_without_information_is_the_filters_random_walk() -> None:
    xy = line_route(0.0, 10.0)[:, :2]
    model = DriftModel(alpha3=0.2, scale_error=0.0, update_min_d_m=0.25, initial_std_m=0.05)
    worst, along = predict_drift(xy, np.zeros((len(xy), 2, 2)), model, directions=np.zeros(len(xy)))
    s = np.arange(len(xy)) * 0.1
    np.testing.assert_allclose(worst, np.sqrt(0.05 ** 2 + 0.2 * 0.25 * s), rtol=1e-9)
    np.testing.assert_allclose(along, worst, rtol=1e-9)
    # The systematic part grows linearly: 1 % of 10 m on top of the random walk.
    sys_only = DriftModel(alpha3=0.0, scale_error=0.01, initial_std_m=0.0)
    w2, _ = predict_drift(xy, np.zeros((len(xy), 2, 2)), sys_only)
    assert w2[-1] == pytest.approx(0.1, rel=1e-6)


def test_information_holds_the_drift_down() -> None:
    xy = line_route(0.0, 10.0)[:, :2]
    info = np.broadcast_to(np.eye(2) * 400.0, (len(xy), 2, 2)).copy()
    model = DriftModel(scale_error=0.0)
    worst, _ = predict_drift(xy, info, model)
    # The Riccati fixed point: a 0.1 m step adds q, then 0.4 of a scan's information (one scan
    # per 0.25 m) corrects: x = x / (1 + i x) + q.
    q, i = model.noise_m2_per_m * 0.1, 400.0 * 0.4
    x = (i * q + np.sqrt((i * q) ** 2 + 4 * i * q)) / (2 * i)
    assert worst[-1] == pytest.approx(np.sqrt(x / (1 + i * x)), rel=1e-6)
    assert worst.max() < 0.061
    # A fix at one pose only resets the drift there, which then grows again.
    extra = np.zeros(len(xy))
    extra[50] = 1e4
    w, _ = predict_drift(xy, np.zeros((len(xy), 2, 2)), DriftModel(), extra[None, :])
    assert w[0, 50] < 0.011 < w[0, 49]
    assert w[0, -1] > w[0, 51]


# ------------------------------------------------------------------ candidates and visibility


def test_candidates_sit_on_the_wall_faces_facing_free_space() -> None:
    occ = corridor_map()
    c = wall_candidates(occ, TagSpec(size_m=0.2), spacing_m=1.0)
    left = np.isclose(c.xy[:, 1], 1.0)
    right = np.isclose(c.xy[:, 1], -1.0)
    assert left.sum() > 15 and right.sum() > 15
    np.testing.assert_allclose(c.normal_yaw_rad[left], -np.pi / 2)
    np.testing.assert_allclose(c.normal_yaw_rad[right], np.pi / 2)
    # The end walls face into the corridor too.
    assert np.any(np.isclose(c.xy[:, 0], 20.0) & np.isclose(c.normal_yaw_rad, np.pi))
    # Spacing: neighbours along the left wall are 1 m apart.
    xs = np.sort(c.xy[left, 0])
    np.testing.assert_allclose(np.diff(xs), 1.0)


def test_a_wall_narrower_than_the_tag_takes_no_tag() -> None:
    # A 0.2 m wide pillar in a room: its faces are 4 cells long.
    occ = box_map([(0.0, 0.0, 6.0, 6.0)], (-1.0, -1.0, 7.0, 7.0), solid=[(3.0, 3.0, 3.2, 3.2)])
    near = np.array([[3.1, 3.1]])
    small = wall_candidates(occ, TagSpec(size_m=0.1), 0.05, near, 0.5)
    big = wall_candidates(occ, TagSpec(size_m=0.3), 0.05, near, 0.5)
    assert len(small.xy) > 0 and len(big.xy) == 0


def test_visibility_respects_range_field_of_view_and_occlusion() -> None:
    occ = box_map([(0.0, 0.0, 10.0, 4.0)], (-1.0, -1.0, 11.0, 5.0), solid=[(5.0, 1.8, 5.4, 2.2)])
    cam = CameraGeometry(mount_x_m=0.0, mount_y_m=0.0, mount_z_m=0.8, mount_yaw_deg=0.0,
                         mount_pitch_deg=0.0)
    tag = TagSpec(size_m=0.2, height_m=0.8, min_px=20.0)
    d_max = tag.max_distance_m(cam)  # 381 px * 0.2 m / 20 px = 3.8 m
    assert d_max == pytest.approx(0.5 * 640 / np.tan(np.radians(40)) * 0.2 / 20)
    # Two tags on the end wall x = 10, facing -x.
    cands = Candidates(np.array([[10.0, 2.0], [10.0, 3.5]]), np.array([np.pi, np.pi]))
    poses = np.array([
        [7.0, 2.0, 0.0],     # 3 m head-on from the first: seen; the second 26.6 deg off, 3.4 m
        [8.5, 3.5, 0.0],     # 1.5 m head-on from the second; the first 45 deg off the axis
        [7.0, 2.0, np.pi],   # facing away
        [2.0, 2.0, 0.0],     # 8 m away: too far
    ])
    vis, rng = visibility(occ, poses, cands, cam, tag)
    assert vis[0, 0] and rng[0, 0] == pytest.approx(3.0)
    assert vis[1, 1] and not vis[1, 0]  # 45 deg + half the tag > the 40 deg half-FOV
    assert not vis[2].any()
    assert not vis[3].any()
    # Occlusion: a tag big enough for 6 m is hidden by the pillar at x 5..5.4 on its line.
    big = TagSpec(size_m=0.6, height_m=0.8, min_px=20.0)
    first = Candidates(cands.xy[:1], cands.normal_yaw_rad[:1])
    hidden, _ = visibility(occ, np.array([[4.0, 2.0, 0.0]]), first, cam, big)
    assert not hidden[0, 0]
    beside, _ = visibility(occ, np.array([[4.0, 3.0, 0.0]]),
                           Candidates(np.array([[10.0, 3.0]]), np.array([np.pi])), cam, big)
    assert beside[0, 0]


# ------------------------------------------------------------------ the cover and the plan


def test_greedy_cover_needs_fewer_tags_than_candidates_and_reaches_the_target() -> None:
    xy = line_route(0.0, 20.0)[:, :2]
    n = len(xy)
    # 20 candidates, each seen over 2 m of route with a strong fix.
    fix = np.zeros((n, 20))
    for c in range(20):
        fix[c * 10:c * 10 + 20, c] = 1e3
    res = greedy_cover(xy, np.zeros((n, 2, 2)), fix, DriftModel(), target_m=0.4, max_tags=20)
    assert res.reached and res.drift_after_m.max() <= 0.4
    assert res.drift_before_m.max() > 0.9
    assert 1 < len(res.chosen) < 10
    assert stretches(res.drift_after_m, 0.4) == []
    assert stretches(np.array([0.5, 0.1, 0.5, 0.5, 0.1]), 0.4) == [(0, 0), (2, 3)]


def test_plan_on_a_corridor_finds_the_blind_stretch_and_covers_it() -> None:
    occ = corridor_map(30.0)
    route = line_route(2.0, 28.0)
    res = plan_tags(occ, route, SHORT_LASER, CameraGeometry(), TagSpec(), DriftModel(),
                    PlanOptions(max_drift_m=0.4))
    assert len(res.stretches) == 1
    st = res.stretches[0]
    # Blind from a few metres after the start until the far end wall comes into range.
    assert 1.0 < st.start_m < 6.0 and 20.0 < st.end_m < 26.0
    assert st.peak_before_m > 0.8 and st.peak_after_m <= 0.4
    assert res.reached and 1 <= len(res.chosen) < 10
    for tp in res.tagmap.tags.values():
        assert tp.position_m[2] == pytest.approx(0.8)
        assert abs(abs(tp.position_m[1]) - 1.0) < 1e-9  # on a side wall
    assert set(st.tags_seen) <= set(res.tagmap.tags) and len(st.tags_seen) >= 1
    # Ids follow the route (the corridor runs along +x): whoever hangs them walks it once.
    xs = [res.tagmap.tags[i].position_m[0] for i in sorted(res.tagmap.tags)]
    assert xs == sorted(xs) and sorted(res.tagmap.tags) == list(range(len(xs)))


def test_a_room_seen_all_round_needs_no_tag() -> None:
    occ = box_map([(0.0, 0.0, 8.0, 6.0)], (-1.0, -1.0, 9.0, 7.0), solid=[(3.0, 2.0, 4.0, 3.0)])
    route = np.array([[1.0, 1.0, 0.0], [7.0, 1.0, 0.0], [7.0, 5.0, 0.0], [1.0, 5.0, 0.0]])
    res = plan_tags(occ, route, LaserGeometry(range_max_m=10.0), CameraGeometry(), TagSpec())
    assert res.stretches == [] and res.chosen == []
    assert res.drift_before_m.max() < 0.1


# ------------------------------------------------------------------ routes


def test_routes_from_csv_and_tum(tmp_path: Path) -> None:
    csv = tmp_path / "r.csv"
    csv.write_text("x,y\n0,0\n1,0\n1,1\n")
    r = read_route(csv)
    np.testing.assert_allclose(r.poses[:, 2], [0.0, np.pi / 2, np.pi / 2])
    tum = tmp_path / "r.tum"
    tum.write_text("1.0 0 0 0 0 0 0 1\n2.0 2 0 0 0 0 0.7071068 0.7071068\n")
    np.testing.assert_allclose(read_route(tum).poses[1], [2.0, 0.0, np.pi / 2], atol=1e-6)
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(PlanError, match=r"line 1: header .* no x and y"):
        read_route(bad)
    run = tmp_path / "run"
    run.mkdir()
    (run / "trajectory.tum").write_text("1.0 0 0 0 0 0 0 1\n2.0 3 0 0 0 0 0 1\n")
    r = read_route(run)
    assert "run folder" in r.source and r.poses[1, 0] == pytest.approx(3.0)
    (run / "run.mcap").write_bytes(b"")  # replay --mcap-out's output: the run is no log
    assert not is_log(run) and is_log(tmp_path / "x.bag")
    with pytest.raises(PlanError, match="neither a run folder"):
        read_route(tmp_path)
    with pytest.raises(PlanError, match="does not exist"):
        read_route(tmp_path / "nope.csv")
    poses, s = resample(read_route(csv).poses, 0.5)
    np.testing.assert_allclose(s, [0.0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_allclose(poses[3, :2], [1.0, 0.5])


def test_a_route_from_a_log_without_odometry_topic_reads_the_tf_odometry(tmp_path: Path) -> None:
    """No ground truth, no Odometry topic: the route is TF odom -> base_link, as replay and the
    survey read a log's odometry (a ground-truth route is refused with the way out)."""
    from tagloc_cli.logs import LogWriter, build, typestore_for

    s = typestore_for("ros1")
    log = tmp_path / "tf_only.bag"
    with LogWriter(log, "ros1") as w:
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        for i in range(5):
            t = 1_000_000_000 + i * 100_000_000
            w.write("/tf", t, build.tf_message(s, [(t, "odom", "base_link", (0.5 * i, 0.1, 0.0),
                                                      (0, 0, 0, 1))]))
    r = read_route(log)
    assert r.source.startswith("odometry of log")
    np.testing.assert_allclose(r.poses, [[0.5 * i, 0.1, 0.0] for i in range(5)], atol=1e-12)
    with pytest.raises(PlanError, match="no ground-truth topic; pass --route-source odometry"):
        read_route(log, "ground-truth")


def test_a_route_off_the_map_or_through_a_wall_is_refused_with_the_place() -> None:
    occ = box_map([(0.0, 0.0, 4.0, 4.0), (5.0, 0.0, 9.0, 4.0)], (-1.0, -1.0, 10.0, 5.0))
    with pytest.raises(PlanError, match=r"crosses a wall .* at \(4\.0\d, 2\.00\) m"):
        check_route(np.array([[1.0, 2.0, 0.0], [8.0, 2.0, 0.0]]), occ, "r", "m")
    open_edge = box_map([(0.0, 0.0, 4.0, 4.0)], (0.0, 0.0, 4.0, 4.0))  # free up to the edge
    with pytest.raises(PlanError, match=r"leaves map 'm' at \(2\.00, 4\.0\d\) m; the map covers "
                       r"x 0\.00\.\.4\.00"):
        check_route(np.array([[2.0, 2.0, 0.0], [2.0, 8.0, 0.0]]), open_edge, "r", "m")
    island = np.full((40, 40), UNKNOWN, np.int8)
    island[:, :20] = FREE  # x 0..1 m free, unmapped beyond
    with pytest.raises(PlanError, match=r"enters unmapped space .* at \(1\.0\d, 0\.50\) m"):
        check_route(np.array([[0.5, 0.5, 0.0], [1.5, 0.5, 0.0]]), OccupancyMap(island, RES), "r", "m")
    empty = OccupancyMap(np.full((20, 20), OCCUPIED, np.int8), RES)
    with pytest.raises(PlanError, match="has no free cell"):
        check_route(np.array([[0.1, 0.1, 0.0], [0.5, 0.5, 0.0]]), empty, "r", "m")


# ------------------------------------------------------------------ the command


def _files(tmp_path: Path) -> tuple[Path, Path]:
    mp = tmp_path / "corr.yaml"
    save_map(corridor_map(30.0), mp)
    route = tmp_path / "route.csv"
    route.write_text("x,y,yaw\n" + "".join(f"{x:.1f},0,0\n" for x in np.arange(2.0, 28.01, 0.5)))
    return mp, route


def run(*args: object) -> tuple[int, str, str]:
    res = CliRunner().invoke(app, ["plan-tags", *map(str, args)])
    return res.exit_code, res.stdout, res.stderr


def one_error_line(code: int, stderr: str) -> str:
    assert code == 2, stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("tagloc: error: "), stderr
    return lines[0]


def test_cli_writes_a_tag_map_replay_reads_and_the_tables(tmp_path: Path) -> None:
    mp, route = _files(tmp_path)
    out = tmp_path / "plan" / "tags.yaml"
    code, stdout, stderr = run(mp, "--route", route, "--out", out, "--laser-range-m", 3,
                               "--no-figure")
    assert code == 0, stderr
    tm = load_tagmap(out)
    assert 1 <= len(tm.tags) < 10
    assert "Blind stretches" in stdout and f"{len(tm.tags)} tags chosen" in stdout
    rows = (tmp_path / "plan" / "tags_poses.csv").read_text().splitlines()
    assert rows[0].startswith("s_m,x_m,y_m,yaw_rad,weakest_dir_rad,weakest_info_per_m2")
    assert len(rows) == 1 + 261
    st = (tmp_path / "plan" / "tags_stretches.csv").read_text().splitlines()
    assert len(st) == 2
    # Existing outputs are refused without --force.
    code, _, stderr = run(mp, "--route", route, "--out", out, "--laser-range-m", 3, "--no-figure")
    assert "exists; pass --force" in one_error_line(code, stderr)


def test_cli_says_why_no_wall_can_be_seen(tmp_path: Path) -> None:
    mp, route = _files(tmp_path)
    out = tmp_path / "t.yaml"
    code, _, stderr = run(mp, "--route", route, "--out", out, "--laser-range-m", 3,
                          "--tag-height-m", 6, "--no-figure")
    line = one_error_line(code, stderr)
    assert "no tag can be seen" in line and "vertical field of view" in line
    code, _, stderr = run(mp, "--route", route, "--out", out, "--laser-range-m", 3,
                          "--min-tag-px", 200, "--no-figure")
    line = one_error_line(code, stderr)
    assert "only up to 0.38 m" in line and "no flat wall" in line
    assert not out.exists()


def test_cli_refuses_a_route_through_walls_and_a_map_without_free_space(tmp_path: Path) -> None:
    mp, _ = _files(tmp_path)
    route = tmp_path / "bad.csv"
    route.write_text("x,y\n5,0\n5,3\n")
    line = one_error_line(*run(mp, "--route", route, "--out", tmp_path / "t.yaml")[::2])
    assert "crosses a wall" in line and "(5.00, 1.0" in line
    solid = tmp_path / "solid.yaml"
    save_map(OccupancyMap(np.full((40, 40), OCCUPIED, np.int8), RES), solid)
    line = one_error_line(*run(solid, "--route", route, "--out", tmp_path / "t.yaml")[::2])
    assert "no free cell" in line


def test_cli_reads_the_filters_noise_from_a_parameters_file(tmp_path: Path) -> None:
    mp, route = _files(tmp_path)
    calm = tmp_path / "calm_params.yaml"
    calm.write_text("amcl:\n  ros__parameters:\n    alpha3: 0.02\n    update_min_d: 0.2\n")
    worst = {}
    for name, extra in (("default", []), ("calm", ["--params", calm])):
        code, stdout, stderr = run(mp, "--route", route, "--out", tmp_path / f"{name}.yaml",
                                   "--laser-range-m", 3, "--no-figure", *extra)
        assert code == 0, stderr
        worst[name] = float(stdout.split("worst drift ")[1].split(" m")[0])
    # alpha3 0.02 per 0.2 m against nav2's 0.2 per 0.25 m: 12.5x less variance per metre.
    assert worst["calm"] < 0.4 * worst["default"]
    bad = tmp_path / "bad.yaml"
    bad.write_text("alpha3: [1]\n")
    line = one_error_line(*run(mp, "--route", route, "--out", tmp_path / "x.yaml", "--params",
                               bad)[::2])
    assert "bad.yaml" in line and "'alpha3' = [1]; expected a number" in line
    # Checked as replay checks it: a misspelt name is refused, not silently ignored.
    bad.write_text("alpah3: 0.02\n")
    line = one_error_line(*run(mp, "--route", route, "--out", tmp_path / "x.yaml", "--params",
                               bad)[::2])
    assert "unknown parameter 'alpah3'; did you mean 'alpha3'?" in line


def test_planned_ids_stay_within_the_tag_family() -> None:
    """tag36h11 has ids 0..586: a --first-id past it, or one leaving too few ids for the tags
    chosen, is refused (the map would name tags nobody can print, and replay refuses it)."""
    from tagloc_cli.errors import PlanError

    occ = corridor_map(30.0)
    route = line_route(2.0, 28.0)
    with pytest.raises(PlanError, match=r"--first-id 587 is not a tag36h11 id; expected 0 \.\. 586"):
        PlanOptions(max_drift_m=0.4, first_id=587).check()
    with pytest.raises(PlanError, match=r"need ids up to .*; tag36h11 has 0 \.\. 586"):
        plan_tags(occ, route, SHORT_LASER, CameraGeometry(), TagSpec(), DriftModel(),
                  PlanOptions(max_drift_m=0.4, first_id=586))
