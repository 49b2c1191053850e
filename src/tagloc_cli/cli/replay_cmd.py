"""``tagloc replay``: a log, a map (and a tag map) -> a run folder with the estimated trajectory.

Every filter parameter is an option under its nav2 name (``--z-hit`` and ``--z_hit`` both work)
and may come from ``--params FILE`` (a plain mapping or a nav2 parameters file, read unchanged).
Precedence: command-line option > ``--params`` file > nav2 default.
"""

from __future__ import annotations

import inspect
import math
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from tagloc_cli.cli.common import check_output_path, err, out, print_warning, user_errors


def _progress_display(quiet: bool) -> Progress | None:
    if quiet:
        return None
    return Progress(
        TextColumn("[bold]replay"),
        BarColumn(),
        TextColumn("{task.fields[logt]:.1f}/{task.total:.1f} s log"),
        TextColumn("{task.fields[ups]:.0f} updates/s"),
        TextColumn("x{task.fields[rtf]:.0f} real time"),
        TimeElapsedColumn(),
        console=err,
        transient=True,
    )


def replay_command(
    log: Path,
    map_path: Path,
    out_dir: Path,
    mode: str,
    tags: Path | None,
    params_file: Path | None,
    seed: int,
    initial_pose: str | None,
    global_init: bool,
    initial_cov: str | None,
    scan_topic: str | None,
    odom_topic: str | None,
    image_topic: str | None,
    camera_info_topic: str | None,
    ground_truth_topic: str | None,
    camera_info: Path | None,
    camera_frame: str | None,
    odom_frame: str,
    base_frame: str | None,
    mcap_out: bool,
    quiet: bool,
    force: bool,
    overrides: dict[str, Any],
) -> None:
    from tagloc_cli.params import load_params_file, split_overrides
    from tagloc_cli.replay import InitialPose, ReplayConfig, ReplayProgress, run_replay, write_run

    with user_errors():
        if not log.exists():
            raise_missing("log", log)
        check_output_path(out_dir, force, "run folder")
        file_params: dict[str, Any] = load_params_file(params_file) if params_file else {}
        filter_params, fusion_params = split_overrides({**file_params, **overrides})
        if mode == "fused" and tags is None:
            from tagloc_cli.errors import ParamError

            raise ParamError("--mode fused needs --tags TAGMAP.yaml (the tags' poses in the map)")
        cov = None
        if initial_cov:
            cov = _parse_cov(initial_cov)
        if global_init:
            init = InitialPose.parse("global", cov)
        elif initial_pose is not None:
            init = InitialPose.parse(initial_pose, cov)
        elif filter_params.get("set_initial_pose") and "initial_pose" in filter_params:
            init = InitialPose.from_nav2(filter_params["initial_pose"], cov)
        else:
            init = InitialPose.parse("gt", cov)
        topics = {k: v for k, v in {
            "scan": scan_topic, "odom": odom_topic, "image": image_topic,
            "camera_info": camera_info_topic, "ground_truth": ground_truth_topic}.items() if v}
        config = ReplayConfig(
            log_path=log, map_path=map_path, mode=mode, params=filter_params, fusion=fusion_params,
            tags_path=tags, seed=seed, initial=init, topics=topics, camera_info_path=camera_info,
            camera_frame=camera_frame, odom_frame=odom_frame, base_frame=base_frame, mcap_out=mcap_out)
        prog = _progress_display(quiet)
        if prog is None:
            result = run_replay(config)
        else:
            with prog:
                task = prog.add_task("replay", total=1.0, logt=0.0, ups=0.0, rtf=0.0)

                def on_progress(p: ReplayProgress) -> None:
                    total = max(p.log_duration_s, p.log_time_s, 1e-9)
                    prog.update(task, completed=p.log_time_s, total=total, logt=p.log_time_s,
                                ups=p.updates / p.wall_s if p.wall_s > 0 else 0.0,
                                rtf=p.log_time_s / p.wall_s if p.wall_s > 0 else 0.0)

                result = run_replay(config, progress=on_progress)
        from tagloc_cli.mcl import AmclParams

        used = AmclParams.from_mapping(filter_params).to_dict()
        write_run(result, out_dir, used)
        for w in result.counters.warnings:
            print_warning(w)
        if not quiet:
            err.print(f"{len(result.records)} updates from {result.counters.counts.get('scans', 0)} scans, "
                      f"{result.log_duration_s:.1f} s of log in {result.wall_s:.1f} s "
                      f"(x{result.realtime_factor:.0f} real time)", highlight=False)
        out.print(str(out_dir), highlight=False, soft_wrap=True)


def raise_missing(what: str, path: Path) -> None:
    from tagloc_cli.errors import LogError

    raise LogError(f"{what} {str(path)!r} does not exist")


def _parse_cov(text: str) -> tuple[float, float, float]:
    from tagloc_cli.errors import ParamError

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != 3 or not all(math.isfinite(v) and v >= 0 for v in vals):
        raise ParamError(f"--initial-cov: expected 'var_x,var_y,var_yaw' (non-negative), got {text!r}")
    return (vals[0], vals[1], vals[2])


def _build_signature() -> tuple[inspect.Signature, list[str]]:
    """The command's signature: fixed options, then one option per tunable parameter."""
    from tagloc_cli.params import tunable_parameters

    P = inspect.Parameter
    fixed = [
        P("log", P.POSITIONAL_OR_KEYWORD, annotation=Annotated[Path, typer.Argument(
            help="Log: ROS1 .bag, ROS2 bag folder (.db3 / .mcap) or standalone .mcap.")]),
        P("map_path", P.KEYWORD_ONLY, annotation=Annotated[Path, typer.Option(
            "--map", help="map_server YAML of the map to localize in.")]),
        P("out_dir", P.KEYWORD_ONLY, annotation=Annotated[Path, typer.Option(
            "--out", help="Run folder to write (trajectory.tum, trajectory.csv, run.json).")]),
        P("mode", P.KEYWORD_ONLY, default="amcl", annotation=Annotated[str, typer.Option(
            "--mode", help="amcl (laser only) or fused (laser + AprilTag fixes).")]),
        P("tags", P.KEYWORD_ONLY, default=None, annotation=Annotated[Path | None, typer.Option(
            "--tags", help="Tag map YAML (needed by --mode fused).")]),
        P("params_file", P.KEYWORD_ONLY, default=None, annotation=Annotated[Path | None, typer.Option(
            "--params", help="YAML of parameters: a plain mapping or a nav2 parameters file.")]),
        P("seed", P.KEYWORD_ONLY, default=0, annotation=Annotated[int, typer.Option(
            "--seed", help="Seed of the run's random generator (same seed, same trajectory).")]),
        P("initial_pose", P.KEYWORD_ONLY, default=None, annotation=Annotated[str | None, typer.Option(
            "--initial-pose", help="'x,y,yaw' in the map frame, or 'gt' (first ground-truth pose). "
            "Default: the params file's initial_pose when set_initial_pose is true, else gt.")]),
        P("global_init", P.KEYWORD_ONLY, default=False, annotation=Annotated[bool, typer.Option(
            "--global", help="Start uniformly over free space (global localization).")]),
        P("initial_cov", P.KEYWORD_ONLY, default=None, annotation=Annotated[str | None, typer.Option(
            "--initial-cov", help="Initial covariance diagonal 'xx,yy,yawyaw' (nav2: 0.25,0.25,0.0685).")]),
        P("scan_topic", P.KEYWORD_ONLY, default=None, annotation=Annotated[str | None, typer.Option(
            "--scan-topic", help="LaserScan topic (default: detected).")]),
        P("odom_topic", P.KEYWORD_ONLY, default=None, annotation=Annotated[str | None, typer.Option(
            "--odom-topic", help="Odometry topic (default: detected).")]),
        P("image_topic", P.KEYWORD_ONLY, default=None, annotation=Annotated[str | None, typer.Option(
            "--image-topic", help="Image or CompressedImage topic (default: detected).")]),
        P("camera_info_topic", P.KEYWORD_ONLY, default=None, annotation=Annotated[str | None, typer.Option(
            "--camera-info-topic", help="CameraInfo topic (default: detected).")]),
        P("ground_truth_topic", P.KEYWORD_ONLY, default=None, annotation=Annotated[str | None, typer.Option(
            "--ground-truth-topic", help="Ground-truth topic (default: detected).")]),
        P("camera_info", P.KEYWORD_ONLY, default=None, annotation=Annotated[Path | None, typer.Option(
            "--camera-info", help="ROS camera calibration YAML, instead of the log's CameraInfo.")]),
        P("camera_frame", P.KEYWORD_ONLY, default=None, annotation=Annotated[str | None, typer.Option(
            "--camera-frame", help="Camera optical frame id, instead of the images' frame_id.")]),
        P("odom_frame", P.KEYWORD_ONLY, default="odom", annotation=Annotated[str, typer.Option(
            "--odom-frame", help="Without an odom topic, odometry is the TF from this frame to the base "
                                 "(nav2's odom_frame_id).")]),
        P("base_frame", P.KEYWORD_ONLY, default=None, annotation=Annotated[str | None, typer.Option(
            "--base-frame", help="Robot base frame (nav2's base_frame_id; default: the odometry's child "
                                 "frame).")]),
        P("mcap_out", P.KEYWORD_ONLY, default=False, annotation=Annotated[bool, typer.Option(
            "--mcap-out", help="Also write run.mcap (pose, particles, map->odom) for Foxglove.")]),
        P("quiet", P.KEYWORD_ONLY, default=False, annotation=Annotated[bool, typer.Option(
            "--quiet", "-q", help="No progress display.")]),
        P("force", P.KEYWORD_ONLY, default=False, annotation=Annotated[bool, typer.Option(
            "--force", help="Overwrite an existing run folder.")]),
    ]
    names = []
    extra = []
    for name, typ, help_text in tunable_parameters():
        names.append(name)
        decls = [f"--{name.replace('_', '-')}"]
        if "_" in name:
            decls.append(f"--{name}")
        extra.append(P(name, P.KEYWORD_ONLY, default=None,
                       annotation=Annotated[typ | None, typer.Option(*decls, help=help_text,
                                                                     rich_help_panel="Filter")]))
    return inspect.Signature(fixed + extra), names


def register(app: typer.Typer) -> None:
    sig, names = _build_signature()
    fixed_names = [p.name for p in sig.parameters.values() if p.name not in names]

    def replay(**kwargs: Any) -> None:
        overrides = {n: kwargs[n] for n in names if kwargs.get(n) is not None}
        fixed = {n: kwargs[n] for n in fixed_names}
        replay_command(
            fixed["log"], fixed["map_path"], fixed["out_dir"], fixed["mode"], fixed["tags"],
            fixed["params_file"], fixed["seed"], fixed["initial_pose"], fixed["global_init"],
            fixed["initial_cov"], fixed["scan_topic"], fixed["odom_topic"], fixed["image_topic"],
            fixed["camera_info_topic"], fixed["ground_truth_topic"], fixed["camera_info"],
            fixed["camera_frame"], fixed["odom_frame"], fixed["base_frame"], fixed["mcap_out"], fixed["quiet"],
            fixed["force"], overrides)

    replay.__signature__ = sig  # type: ignore[attr-defined]
    replay.__doc__ = "Replay a log through AMCL (or AMCL + AprilTag fusion) and write a run folder."
    app.command("replay")(replay)
