"""``tagloc plan-tags``: where the laser is blind along a route, and where tags should go."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer
from rich import box
from rich.table import Table

from tagloc_cli.cli.common import check_output_path, err, print_table, print_warning, user_errors
from tagloc_cli.errors import ParamError

HELP = "\n\n".join([
    "Plan AprilTags for a route on a map: find the stretches where a laser-only filter drifts, "
    "and choose the fewest wall tags that keep the predicted drift below --max-drift-m.",
    "ROUTE is a log (its ground truth, or --route-source odometry), a run folder, a TUM file or "
    "a CSV of poses (x,y[,yaw]). A log also gives the laser's range, field of view and mount, "
    "and the camera's resolution, focal length and mount (camera_info, TF); options override "
    "them. At every --step-m of the route a scan is rendered on the map and its Fisher "
    "information about the pose computed; where it is weak the filter's motion noise adds up "
    "(the drift model: --alpha3 per --update-min-d, or --params; --odom-scale-error). Candidate "
    "tags hang on walls facing free space at --tag-height-m; a camera pose sees one inside its "
    "field of view, unoccluded, within --max-incidence-deg, and at least --min-tag-px pixels "
    "across.",
    "Writes OUT (the tag map 'replay --tags' reads), OUT_poses.csv (per pose: the weakest "
    "direction, its information, the predicted std along it, the drift before and after), "
    "OUT_stretches.csv and OUT.png; prints the blind stretches before and after. Check the plan "
    "with 'tagloc simulate --map MAP --tags OUT --route ROUTE'.",
])


def _numbers(option: str, text: str | None, n: int) -> list[float] | None:
    if text is None:
        return None
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n:
        raise ParamError(f"{option} must be {n} comma-separated numbers, got {text!r}")
    return vals


def register(app: typer.Typer) -> None:
    app.command("plan-tags", help=HELP)(plan_tags_cmd)


def plan_tags_cmd(
    map_path: Annotated[Path, typer.Argument(help="The map (map_server YAML).", show_default=False)],
    route: Annotated[Path, typer.Option(help="The route: a log, a run folder, a TUM or CSV file.",
                                        show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="The tag map to write (YAML).",
                                      show_default=False)],
    route_source: Annotated[str, typer.Option(
        help="For a log: auto (ground truth, else odometry), ground-truth or odometry.")] = "auto",
    max_drift_m: Annotated[float, typer.Option(help="Target: the predicted drift (largest position "
                                               "std) allowed anywhere on the route, m.")] = 0.4,
    step_m: Annotated[float, typer.Option(help="Route poses every this many metres.")] = 0.1,
    spacing_m: Annotated[float, typer.Option(help="Candidate tags every this many metres along "
                                             "a wall.")] = 0.5,
    max_tags: Annotated[int, typer.Option(help="At most this many tags.")] = 100,
    first_id: Annotated[int, typer.Option(help="Id of the first planned tag.")] = 0,
    laser_range_m: Annotated[float | None, typer.Option(help="Laser range_max, m (default: the "
                                                        "log's, else 20).")] = None,
    laser_fov_deg: Annotated[float | None, typer.Option(help="Laser field of view, deg (default: "
                                                        "the log's, else 270).")] = None,
    laser_mount: Annotated[str | None, typer.Option(help="Laser in base_link as x,y,yaw_deg "
                                                    "(default: the log's TF, else 0.2,0,0).")] = None,
    laser_beams: Annotated[int | None, typer.Option(
        help="Beams the filter uses (nav2 max_beams; default: --params', else 60).")] = None,
    laser_sigma_m: Annotated[float | None, typer.Option(
        help="Likelihood-field sigma_hit, m (default: --params', else 0.2).")] = None,
    base_frame: Annotated[str | None, typer.Option(
        help="The robot's frame in the log's TF (default: --params' base_frame_id, else "
             "base_link).")] = None,
    params: Annotated[Path | None, typer.Option(
        "--params", help="The filter's parameters file (tagloc or nav2, as 'replay --params' "
        "reads; e.g. from calibrate-odometry): alpha3, update_min_d, max_beams, sigma_hit, "
        "base_frame_id. Options override it.")] = None,
    camera_size: Annotated[str | None, typer.Option(
        help="Camera resolution WIDTHxHEIGHT, px (default: the log's camera_info, else "
             "640x480).")] = None,
    camera_hfov_deg: Annotated[float | None, typer.Option(
        help="Camera horizontal field of view, deg (default: from the log's camera_info, "
             "else 80).")] = None,
    camera_mount: Annotated[str | None, typer.Option(
        help="Camera in base_link as x,y,z,yaw_deg,pitch_deg (yaw to the left, pitch > 0 looks "
             "down; default: the log's TF, else 0.15,0.05,0.45,30,-5).")] = None,
    camera_rate_hz: Annotated[float, typer.Option(help="Camera frames per second.")] = 5.0,
    speed_mps: Annotated[float, typer.Option(help="Driving speed (frames per metre), m/s.")] = 0.5,
    tag_size_m: Annotated[float, typer.Option(help="Tag size (black square's side), m.")] = 0.2,
    tag_height_m: Annotated[float, typer.Option(help="Height of the tags' centres, m.")] = 0.8,
    min_tag_px: Annotated[float, typer.Option(help="Detection rule: the black square at least "
                                              "this many pixels across.")] = 20.0,
    max_incidence_deg: Annotated[float, typer.Option(help="Largest angle between a tag's normal "
                                                     "and the line of sight, deg.")] = 60.0,
    alpha3: Annotated[float | None, typer.Option(
        help="The filter's alpha3 (translation noise from translation): the drift where the "
             "laser is blind (default: --params', else nav2's 0.2).")] = None,
    odom_scale_error: Annotated[float, typer.Option(help="Odometry systematic distance error "
                                                    "(wheel radius), fraction.")] = 0.01,
    update_min_d: Annotated[float | None, typer.Option(
        help="The filter's update_min_d (one scan per this many metres), m (default: --params', "
             "else 0.25).")] = None,
    figure: Annotated[bool, typer.Option(help="Write the figure OUT.png.")] = True,
    force: Annotated[bool, typer.Option(help="Overwrite existing outputs.")] = False,
) -> None:
    from tagloc_cli.maps import load_map
    from tagloc_cli.planning.information import DriftModel
    from tagloc_cli.planning.outputs import side_paths, write_plan
    from tagloc_cli.planning.plan import PlanOptions, plan_tags
    from tagloc_cli.planning.route import check_route, is_log, read_route
    from tagloc_cli.planning.sensors import (
        CameraGeometry,
        LaserGeometry,
        TagSpec,
        sensors_from_log,
    )

    with user_errors():
        from tagloc_cli.mcl import AmclParams
        from tagloc_cli.params import load_filter_params

        # The file read and checked as replay reads it; without one, nav2's defaults.
        filt, given = load_filter_params(params) if params is not None else (AmclParams(), {})
        alpha3 = filt.alpha3 if alpha3 is None else alpha3
        update_min_d = filt.update_min_d if update_min_d is None else update_min_d
        laser_beams = filt.max_beams if laser_beams is None else laser_beams
        laser_sigma_m = filt.sigma_hit if laser_sigma_m is None else laser_sigma_m
        if base_frame is None:
            base_frame = str(given.get("base_frame_id", "base_link"))
        for name, value in (("--alpha3", alpha3),
                            ("--odom-scale-error", odom_scale_error)):
            if not value >= 0:
                raise ParamError(f"{name} must be >= 0, got {value:g}")
        if not update_min_d > 0:
            raise ParamError(f"--update-min-d must be > 0, got {update_min_d:g}")
        size = None
        if camera_size is not None:
            try:
                width, height = (int(v) for v in camera_size.lower().split("x"))
            except ValueError:
                raise ParamError(f"--camera-size must be WIDTHxHEIGHT, got {camera_size!r}") from None
            size = (width, height)
        cam_vals = _numbers("--camera-mount", camera_mount, 5)
        # OUT itself first: its side files' names are derived from it ('--out .' has none)
        check_output_path(out, force, inputs=(map_path, route, params))
        side = side_paths(out)
        for p in [side["poses"], side["stretches"]] + ([side["figure"]] if figure else []):
            check_output_path(p, force, inputs=(map_path, route, params))
        occ = load_map(map_path)
        rt = read_route(route, route_source)
        check_route(rt.poses, occ, f"{str(route)!r}", str(map_path))
        laser = LaserGeometry(beams=laser_beams, sigma_m=laser_sigma_m)
        camera = CameraGeometry()
        if is_log(route):
            laser, camera = sensors_from_log(route, laser, camera, base_frame)
        if laser_range_m is not None:
            laser = replace(laser, range_max_m=laser_range_m)
        if laser_fov_deg is not None:
            half = math.radians(laser_fov_deg) / 2
            laser = replace(laser, angle_min_rad=-half, angle_max_rad=half)
        mount = _numbers("--laser-mount", laser_mount, 3)
        if mount is not None:
            laser = replace(laser, mount_x_m=mount[0], mount_y_m=mount[1],
                            mount_yaw_rad=math.radians(mount[2]))
        if size is not None:
            camera = replace(camera, width_px=size[0], height_px=size[1])
        if camera_hfov_deg is not None:
            camera = replace(camera, hfov_deg=camera_hfov_deg)
        if cam_vals is not None:
            camera = replace(camera, mount_x_m=cam_vals[0], mount_y_m=cam_vals[1],
                             mount_z_m=cam_vals[2], mount_yaw_deg=cam_vals[3],
                             mount_pitch_deg=cam_vals[4])
        tag = TagSpec(size_m=tag_size_m, height_m=tag_height_m, min_px=min_tag_px,
                      max_incidence_deg=max_incidence_deg)
        model = DriftModel(alpha3, odom_scale_error, update_min_d)
        options = PlanOptions(max_drift_m, step_m, spacing_m, max_tags, first_id, camera_rate_hz,
                              speed_mps)

        # A plan takes seconds: a transient status line on a terminal, nothing in a log (so an
        # error stays the one line on stderr).
        if err.is_terminal:
            with err.status("plan-tags") as status:
                res = plan_tags(occ, rt.poses, laser, camera, tag, model, options,
                                lambda msg: status.update(f"plan-tags: {msg}"))
        else:
            res = plan_tags(occ, rt.poses, laser, camera, tag, model, options)
        title = (f"{map_path.name}: route {rt.source}, {len(res.chosen)} tags, target "
                 f"{max_drift_m:g} m")
        written = write_plan(occ, res, out, title, figure)
        table = Table(title=f"Blind stretches (predicted drift > {max_drift_m:g} m, laser only)",
                      box=box.SIMPLE_HEAD, title_justify="left", pad_edge=False)
        for col in ("from, m", "to, m", "length, m", "peak drift before, m",
                    "peak drift after, m", "tags seen"):
            table.add_column(col, justify="right")
        for st in res.stretches:
            table.add_row(f"{st.start_m:.1f}", f"{st.end_m:.1f}", f"{st.end_m - st.start_m:.1f}",
                          f"{st.peak_before_m:.3f}", f"{st.peak_after_m:.3f}",
                          " ".join(str(i) for i in st.tags_seen) or "-")
        print_table(table)
        typer.echo(f"route {res.s_m[-1]:.1f} m ({rt.source}); laser range "
                   f"{laser.range_max_m:g} m; tags seen up to {res.max_detect_m:.2f} m head-on; "
                   f"{len(res.candidates.xy)} wall candidates; {len(res.chosen)} tags chosen; "
                   f"worst drift {res.drift_before_m.max():.3f} m -> {res.drift_after_m.max():.3f} m")
        if not res.reached:
            print_warning(f"the target {max_drift_m:g} m is not reached everywhere: no visible "
                          f"tag brings the remaining poses below it (see {side['poses']})")
        typer.echo("wrote " + ", ".join(str(p) for p in written))
