"""``tagloc replay``: a log, a map (and a tag map) -> a run folder with the estimated trajectory.

Every filter parameter is an option under its nav2 name (``--z-hit`` and ``--z_hit`` both work)
and may come from ``--params FILE`` (a plain mapping or a nav2 parameters file, read unchanged).
Precedence: command-line option > ``--params`` file > nav2 default.

The options become one :class:`tagloc_cli.replay.ReplayConfig`; the filter's options are not
written out here but generated from the parameter table (:func:`tagloc_cli.params.tunable_parameters`)
and appended to :func:`replay`'s own options in :func:`register`.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from tagloc_cli.cli.common import check_output_path, err, out, print_warning, user_errors

if TYPE_CHECKING:
    from rich.progress import Progress

    from tagloc_cli.replay import InitialPose, ReplayConfig, ReplayResult


def _progress_display(quiet: bool) -> Progress | None:
    if quiet:
        return None
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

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


def replay(
    log: Annotated[Path, typer.Argument(
        help="Log: ROS1 .bag, ROS2 bag folder (.db3 / .mcap) or standalone .mcap.")],
    *,
    map_path: Annotated[Path, typer.Option(
        "--map", help="map_server YAML of the map to localize in.")],
    out_dir: Annotated[Path, typer.Option(
        "--out", help="Run folder to write (trajectory.tum, trajectory.csv, run.json).")],
    mode: Annotated[str, typer.Option(
        "--mode", help="amcl (laser only) or fused (laser + AprilTag fixes).")] = "amcl",
    tags: Annotated[Path | None, typer.Option(
        "--tags", help="Tag map YAML (needed by --mode fused).")] = None,
    params_file: Annotated[Path | None, typer.Option(
        "--params", help="YAML of parameters: a plain mapping or a nav2 parameters file.")] = None,
    seed: Annotated[int, typer.Option(
        "--seed", min=0, help="Seed of the run's random generator (same seed, same trajectory).")] = 0,
    initial_pose: Annotated[str | None, typer.Option(
        "--initial-pose", help="'x,y,yaw' in the map frame, 'gt' (first ground-truth pose) or "
        "'global' (as --global). Default: the params file's initial_pose when set_initial_pose is "
        "true, else gt.")] = None,
    global_init: Annotated[bool, typer.Option(
        "--global", help="Start uniformly over free space (global localization).")] = False,
    initial_cov: Annotated[str | None, typer.Option(
        "--initial-cov", help="Initial covariance diagonal 'xx,yy,yawyaw' (nav2: 0.25,0.25,0.0685).")] = None,
    scan_topic: Annotated[str | None, typer.Option(
        "--scan-topic", help="LaserScan topic (default: the --params file's scan_topic when the log "
                             "has it, else detected).")] = None,
    odom_topic: Annotated[str | None, typer.Option(
        "--odom-topic", help="Odometry topic (default: detected).")] = None,
    image_topic: Annotated[str | None, typer.Option(
        "--image-topic", help="Image or CompressedImage topic (default: detected).")] = None,
    camera_info_topic: Annotated[str | None, typer.Option(
        "--camera-info-topic", help="CameraInfo topic (default: detected).")] = None,
    ground_truth_topic: Annotated[str | None, typer.Option(
        "--ground-truth-topic", help="Ground-truth topic (default: detected).")] = None,
    camera_info: Annotated[Path | None, typer.Option(
        "--camera-info", help="ROS camera calibration YAML, instead of the log's CameraInfo.")] = None,
    camera_frame: Annotated[str | None, typer.Option(
        "--camera-frame", help="Camera optical frame id, instead of the images' frame_id.")] = None,
    odom_frame: Annotated[str, typer.Option(
        "--odom-frame", help="Without an odom topic, odometry is the TF from this frame to the base "
                             "(nav2's odom_frame_id; left at 'odom', the --params file's "
                             "odom_frame_id when the log's TF has it).")] = "odom",
    base_frame: Annotated[str | None, typer.Option(
        "--base-frame", help="Robot base frame (nav2's base_frame_id; default: the --params file's "
                             "base_frame_id when the log's TF has it, else the odometry's child "
                             "frame). Not the map or odometry frame.")] = None,
    odom_max_gap_s: Annotated[float, typer.Option(
        "--odom-max-gap", help="Longest odometry gap (s) a scan is interpolated across (tf2's buffer "
                               "length, as nav2 reads odometry); scans in longer gaps are skipped.")] = 10.0,
    mcap_out: Annotated[bool, typer.Option(
        "--mcap-out", help="Also write run.mcap for Foxglove (map, scans, TF, particles, estimate and "
                           "ground-truth paths, error, tags and fixes) and print how to open it.")] = False,
    degrade: Annotated[list[str] | None, typer.Option(
        "--degrade", help="NAME=VALUE: a replay-time error of the tag pipeline (tag_map_m, "
                          "focal_pct, mount_yaw_deg, detection_dropout, false_id_rate, ...; "
                          "'tagloc experiment --list-sweeps'), drawn from --seed. Repeatable.")] = None,
    quiet: Annotated[bool, typer.Option(
        "--quiet", "-q", help="No progress display.")] = False,
    force: Annotated[bool, typer.Option(
        "--force", help="Overwrite an existing run folder.")] = False,
    **filter_options: Any,
) -> None:
    """Replay a log through AMCL (or AMCL + AprilTag fusion) and write a run folder."""
    from tagloc_cli.params import load_params_file, split_overrides
    from tagloc_cli.replay import ReplayConfig

    # typer passes the generated options in the parameter table's order; unset ones are None
    overrides = {n: v for n, v in filter_options.items() if v is not None}
    with user_errors():
        if not log.exists():
            raise_missing("log", log)
        check_output_path(out_dir, force, "run folder", folder=True,
                          inputs=(log, map_path, tags, params_file, camera_info))
        file_params: dict[str, Any] = load_params_file(params_file) if params_file else {}
        filter_params, fusion_params = split_overrides({**file_params, **overrides})
        if mode == "fused" and tags is None:
            from tagloc_cli.errors import ParamError

            raise ParamError("--mode fused needs --tags TAGMAP.yaml (the tags' poses in the map)")
        init = _initial_pose(initial_pose, global_init, initial_cov, filter_params)
        topics = {k: v for k, v in {
            "scan": scan_topic, "odom": odom_topic, "image": image_topic,
            "camera_info": camera_info_topic, "ground_truth": ground_truth_topic}.items() if v}
        config = ReplayConfig(
            log_path=log, map_path=map_path, mode=mode, params=filter_params, fusion=fusion_params,
            tags_path=tags, seed=seed, initial=init, topics=topics, camera_info_path=camera_info,
            camera_frame=camera_frame, odom_frame=odom_frame, base_frame=base_frame, mcap_out=mcap_out,
            odom_max_gap_s=odom_max_gap_s, degradation=_degradation(degrade or [], mode))
        from tagloc_cli.mcl import AmclParams

        # an error names where the value came from: the file or the option
        sources = {k: f"parameters file {str(params_file)!r}" for k in file_params}
        sources.update({k: _option_name(k, v) for k, v in overrides.items()})
        used = AmclParams.from_mapping(filter_params, sources=sources).to_dict()
        # the fusion's values too, before the log is read, in every mode (a typo is one in amcl too)
        from tagloc_cli.fusion import FusionParams

        FusionParams.from_mapping(fusion_params, sources=sources)
        if mode != "fused":
            _warn_unused_fusion_inputs(tags, camera_info, camera_frame, fusion_params, overrides)
        result = _run_replay(config, quiet, out_dir, used)
        for w in result.counters.warnings:
            print_warning(w)
        if not quiet:
            err.print(f"{len(result.records)} updates from {result.counters.counts.get('scans', 0)} scans, "
                      f"{result.log_duration_s:.1f} s of log in {result.wall_s:.1f} s "
                      f"(x{result.realtime_factor:.0f} real time){_mcap_note(result)}", highlight=False,
                      soft_wrap=True)
            if result.fusion_stats:  # what the tags did (a run of none is warned of above)
                fs = result.fusion_stats
                err.print(f"tag fixes: {fs['fixes_accepted']} accepted of {fs['fixes']} "
                          f"({result.counters.counts.get('detections', 0)} detections in "
                          f"{fs['frames_detected']} frames)", highlight=False, soft_wrap=True)
            if result.mcap is not None:
                from tagloc_cli.replay.mcap_out import layout_path

                err.print(f"open {str(out_dir / 'run.mcap')!r} in Foxglove (Open local file), then "
                          f"Layouts > Import from file: {str(layout_path())!r}", highlight=False, soft_wrap=True)
        out.print(str(out_dir), highlight=False, soft_wrap=True)


def _warn_unused_fusion_inputs(tags: Path | None, camera_info: Path | None,
                               camera_frame: str | None, fusion_params: dict[str, Any],
                               overrides: dict[str, Any]) -> None:
    """One warning for the tag-fusion inputs given on the command line of a laser-only run (a
    forgotten --mode fused, else a silently laser-only run); the tag map is still read, so that a
    bad one is refused as in fused mode. A parameters file's tag_* keys are not warned of: one
    file serves a robot's amcl and fused runs."""
    given = [name for name, value in (("--tags", tags), ("--camera-info", camera_info),
                                      ("--camera-frame", camera_frame)) if value is not None]
    given += [_option_name(k, overrides[k]) for k in fusion_params if k in overrides]
    if tags is not None:
        from tagloc_cli.tagmap import load_tagmap

        load_tagmap(tags)
    if given:
        verb = "is" if len(given) == 1 else "are"
        print_warning(f"{', '.join(given)} {verb} used only with --mode fused; this run is laser-only")


def _option_name(name: str, value: Any = None) -> str:
    """The command-line option of parameter ``name`` (--detector for tag_detector, --z-hit), the
    spelling that gives ``value`` for a flag pair (--no-refine-edges for False)."""
    on, _, off = _DETECTOR_OPTIONS.get(name, f"--{name.replace('_', '-')}").partition("/")
    return off if off and value is False else on


def _initial_pose(initial_pose: str | None, global_init: bool, initial_cov: str | None,
                  filter_params: dict[str, Any]) -> InitialPose:
    """--global, else --initial-pose, else the params file's initial_pose (when set_initial_pose),
    else the first ground-truth pose; --initial-cov for any of them but a global start (a pose
    with --global is refused here; a covariance for a global start by InitialPose.check, which
    every replay passes: both would be dropped)."""
    from tagloc_cli.replay import InitialPose

    cov = None
    if initial_cov:
        cov = _parse_cov(initial_cov)
    if global_init and initial_pose not in (None, "global"):
        from tagloc_cli.errors import ParamError

        raise ParamError(f"a global start (--global) and --initial-pose {initial_pose!r}: a global "
                         "start is uniform over the map's free space and takes no pose; give one or "
                         "the other")
    if global_init:
        init, init.source = InitialPose.parse("global", cov), "--global"
    elif initial_pose is not None:
        init, init.source = InitialPose.parse(initial_pose, cov), "--initial-pose"
    elif filter_params.get("set_initial_pose") and "initial_pose" in filter_params:
        init = InitialPose.from_nav2(filter_params["initial_pose"], cov)
        init.source = "--params initial_pose (set_initial_pose: true)"
    else:
        init, init.source = InitialPose.parse("gt", cov), "default (the first ground-truth pose)"
    init.cov_source = "--initial-cov"
    init.check()
    return init


def _mcap_note(result: ReplayResult) -> str:
    if result.mcap is None:
        return ""
    return f"; run.mcap {result.mcap.size_bytes / 1e6:.1f} MB written in {result.mcap.write_s:.1f} s of it"


def _run_replay(config: ReplayConfig, quiet: bool, out_dir: Path, used: dict[str, Any]) -> ReplayResult:
    """The replay into its run folder, with a progress bar on stderr unless ``quiet``."""
    from tagloc_cli.replay import ReplayProgress, replay_to_folder

    prog = _progress_display(quiet)
    if prog is None:
        return replay_to_folder(config, out_dir, used)
    with prog:
        task = prog.add_task("replay", total=1.0, logt=0.0, ups=0.0, rtf=0.0)

        def on_progress(p: ReplayProgress) -> None:
            total = max(p.log_duration_s, p.log_time_s, 1e-9)
            prog.update(task, completed=p.log_time_s, total=total, logt=p.log_time_s,
                        ups=p.updates / p.wall_s if p.wall_s > 0 else 0.0,
                        rtf=p.log_time_s / p.wall_s if p.wall_s > 0 else 0.0)

        return replay_to_folder(config, out_dir, used, progress=on_progress)


def raise_missing(what: str, path: Path) -> None:
    from tagloc_cli.errors import LogError

    raise LogError(f"{what} {str(path)!r} does not exist")


def _parse_cov(text: str) -> tuple[float, float, float]:
    from tagloc_cli.errors import ParamError

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    from tagloc_cli.mcl.params import MAX_INITIAL_VAR

    if len(vals) != 3 or not all(0 <= v <= MAX_INITIAL_VAR for v in vals):  # NaN fails too
        raise ParamError(f"--initial-cov: expected 'var_x,var_y,var_yaw' (each in [0, "
                         f"{MAX_INITIAL_VAR:g}]), got {text!r}")
    return (vals[0], vals[1], vals[2])


# Fusion parameters of the tag detector: the option names detect and tag-survey use (one name on
# every command), except --detect-ahead, replay's only (a replay's worker thread: detect and
# tag-survey have none); the parameter's own spellings (--tag-detector, --tag_detector) stay as
# hidden aliases, and params files and manifests keep the tag_* names.
_DETECTOR_OPTIONS = {
    "tag_detector": "--detector",
    "tag_quad_decimate": "--quad-decimate",
    "tag_refine_edges": "--refine-edges/--no-refine-edges",
    "tag_decode_sharpening": "--decode-sharpening",
    "tag_nthreads": "--nthreads",
    "tag_detect_ahead": "--detect-ahead",
    "tag_min_decision_margin": "--min-decision-margin",
}
_ALIAS = "__alias"


def _filter_options() -> list[inspect.Parameter]:
    """One option per tunable parameter, under its nav2 name (``--z-hit`` and ``--z_hit``)."""
    from tagloc_cli.params import tunable_parameters

    P = inspect.Parameter
    extra = []
    for name, typ, help_text in tunable_parameters():
        decls = [f"--{name.replace('_', '-')}"]
        if "_" in name:
            decls.append(f"--{name}")
        if name in _DETECTOR_OPTIONS:
            extra.append(P(name + _ALIAS, P.KEYWORD_ONLY, default=None, annotation=Annotated[
                typ | None, typer.Option(*decls, hidden=True)]))
            decls = [_DETECTOR_OPTIONS[name]]
            help_text = f"{help_text}; params files: {name}"
        extra.append(P(name, P.KEYWORD_ONLY, default=None,
                       annotation=Annotated[typ | None, typer.Option(*decls, help=help_text,
                                                                     rich_help_panel="Filter")]))
    return extra


def _merge_aliases(options: dict[str, Any]) -> None:
    """Hidden alias spellings into their parameter (the alias when only it is given)."""
    for key in [k for k in options if k.endswith(_ALIAS)]:
        value = options.pop(key)
        name = key[: -len(_ALIAS)]
        if options.get(name) is None:
            options[name] = value


def register(app: typer.Typer) -> None:
    def command(**options: Any) -> None:
        _merge_aliases(options)
        replay(**options)

    command.__doc__ = replay.__doc__
    app.command("replay")(command)


def complete_options(command: Any) -> None:
    """Called (cli/app.py) before the command's options are built, not for the root's help line:
    the options generated from the parameter tables cost the import of the parameter modules."""
    # typer reads a command's options from its signature: replay's own, then the generated ones
    # in place of its **filter_options (a wrapper carries them, so replay's signature stays its own).
    own = [p for p in inspect.signature(replay, eval_str=True).parameters.values()
           if p.kind is not inspect.Parameter.VAR_KEYWORD]
    command.__signature__ = inspect.Signature(own + _filter_options())


def _degradation(items: list[str], mode: str) -> Any:
    """``--degrade NAME=VALUE`` items as a fusion.degrade.Degradation (None without any)."""
    if not items:
        return None
    from tagloc_cli.errors import ParamError
    from tagloc_cli.fusion.degrade import Degradation

    if mode != "fused":
        raise ParamError("--degrade applies to the tag pipeline: it needs --mode fused")
    values: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ParamError(f"--degrade {item!r}: expected NAME=VALUE, e.g. tag_map_m=0.05")
        name, value = item.split("=", 1)
        values[name.strip()] = value.strip()
    return Degradation.from_mapping(values, "--degrade")

