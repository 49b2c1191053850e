"""``tagloc simulate``: write a simulated ROS log (and the world's maps) for a world."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from typer.core import TyperCommand

from tagloc_cli.cli.common import check_output_path, err, print_warning, user_errors
from tagloc_cli.errors import ParamError, SimError
from tagloc_cli.io_utils import check_input_file, read_yaml

if TYPE_CHECKING:  # the simulator (numpy, OpenCV, the log writer) is imported when it runs
    from tagloc_cli.sim.config import SimConfig
    from tagloc_cli.sim.run import SimResult
    from tagloc_cli.sim.worlds import World

_WORLDS, _SAMPLES = "\x00worlds\x00", "\x00samples\x00"  # placeholders in the help


class _NamesInHelp(TyperCommand):
    """simulate's help names the worlds and samples; they are read (sim.worlds imports numpy
    and OpenCV) when this command's options are first needed, not for ``tagloc --help``."""

    _names_filled = False

    def get_params(self, ctx: Any) -> Any:
        if not self._names_filled:
            from tagloc_cli.sim.samples import SAMPLES
            from tagloc_cli.sim.worlds import WORLDS

            self._names_filled = True
            for param in self.params:
                text = getattr(param, "help", None)
                if text:
                    param.help = (text.replace(_WORLDS, ", ".join(sorted(WORLDS)))  # type: ignore[attr-defined]
                                  .replace(_SAMPLES, ", ".join(SAMPLES)))
        return super().get_params(ctx)


def _positive(option: str, value: float | None, allow_zero: bool = False) -> None:
    if value is None:
        return
    ok = value >= 0 if allow_zero else value > 0
    if not ok or value != value:
        want = ">= 0" if allow_zero else "> 0"
        raise ParamError(f"{option} must be {want}, got {value:g}")


def _parse_distortion(text: str) -> tuple[float, float, float, float, float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ParamError(f"--distortion must be 5 numbers k1,k2,p1,p2,k3, got {text!r}") from None
    if len(vals) != 5:
        raise ParamError(f"--distortion must be 5 numbers k1,k2,p1,p2,k3, got {text!r}")
    return (vals[0], vals[1], vals[2], vals[3], vals[4])


def _summary(res: SimResult) -> None:
    counts = ", ".join(f"{k} {v}" for k, v in sorted(res.counts.items()))
    typer.echo(f"{res.out_path}: {res.format}, world {res.world}, {res.duration_s:.1f} s of log, "
              f"{res.bytes / 1e6:.2f} MB, {res.wall_s:.1f} s wall ({res.realtime_factor:.1f}x "
              "real time)")
    typer.echo(f"  messages: {counts}")
    for name, st in res.stages.items():
        share = st.frames_with_tag / st.frames if st.frames else 0.0
        typer.echo(f"  stage {name}: {st.frames} frames, {st.frames_with_tag} with a tag in view "
                  f"({share:.0%})")


def _run(cfg: SimConfig, path: Path, force: bool, world: World | None = None) -> SimResult:
    from rich.progress import BarColumn, Progress, TextColumn

    from tagloc_cli.sim.run import simulate

    with Progress(TextColumn("simulate"), BarColumn(), TextColumn("{task.completed:.0f}/"
                  "{task.total:.0f} s"), console=err, transient=True) as bar:
        task = bar.add_task("sim", total=1.0)

        def report(done_s: float, total_s: float) -> None:
            bar.update(task, completed=done_s, total=total_s)

        return simulate(cfg, path, report, force=force, world=world)


def _names_the_log(out_path: Path, file_name: str, fmt: str | None) -> bool:
    """Whether ``--out`` of one sample names the log itself (the sample's own file name, a log
    suffix, an existing rosbag2 folder, or a path with --format), not, as with ``--sample
    all``, the folder the sample's file is written into (created if missing)."""
    from tagloc_cli.log_files import LOG_SUFFIXES

    return (fmt is not None or out_path.name == file_name
            or out_path.suffix.lower() in LOG_SUFFIXES or (out_path / "metadata.yaml").is_file())


def _sample_format(target: Path, name: str, file_name: str, sample_format: str,
                   fmt: str | None) -> str:
    """The format sample ``name`` is written in at ``target``: --format's when given, else the
    sample's own, whose file kind ``target`` must fit (said without naming an option not given)."""
    from tagloc_cli.sim.run import infer_format

    if fmt is not None:
        return infer_format(target, fmt)
    try:
        return infer_format(target, sample_format)
    except SimError:
        kind = "a rosbag2 folder" if sample_format.startswith("ros2-") else \
            f"a {Path(file_name).suffix} file"
        raise SimError(f"output {str(target)!r}: sample {name} is {kind} ({file_name!r}, "
                       f"{sample_format}); give --out a folder to write it into, or a name of "
                       "that kind") from None


def _world_from_files(map_path: Path, tags_path: Path | None, route: Path,
                      route_source: str) -> World:
    from tagloc_cli.maps import load_map
    from tagloc_cli.planning.route import check_route, read_route
    from tagloc_cli.sim.map_world import world_from_files
    from tagloc_cli.tagmap import frame_id_warning, load_tagmap

    occ = load_map(map_path)
    tagmap = load_tagmap(tags_path) if tags_path is not None else None
    # the tags are placed in --map's frame whatever frame the file names: said once, not refused
    note = None if tagmap is None else frame_id_warning(
        tagmap, str(tags_path), frame_of="the simulated map's frame")
    if note is not None:
        print_warning(note)
    rt = read_route(route, route_source)
    check_route(rt.poses, occ, f"{str(route)!r}", str(map_path))
    return world_from_files(occ, tagmap, rt.poses, map_path.stem)


def register(app: typer.Typer) -> None:
    @app.command("simulate", cls=_NamesInHelp)
    def simulate_cmd(
        world: Annotated[str | None, typer.Argument(
            help=f"World to simulate: {_WORLDS}.", show_default=False)] = None,
        out_path: Annotated[Path | None, typer.Option(
            "--out", "-o", help="Output log: .bag (ROS1), .mcap (standalone MCAP) or a folder "
            "(rosbag2). With --sample: the folder the sample's file is written into (created if "
            "missing), unless it names the log itself (a .bag/.mcap name, or with --format).")] = None,
        fmt: Annotated[str | None, typer.Option(
            "--format", help="ros1, ros2-mcap, ros2-sqlite3, mcap or mcap-ros1 (default: from "
            "the --out suffix).")] = None,
        seed: Annotated[int | None, typer.Option(min=0, help="Random seed (default 0).")] = None,
        duration: Annotated[float | None, typer.Option(
            help="Seconds of log (default: the scripted path's length).")] = None,
        speed: Annotated[float | None, typer.Option(help="Cruise speed, m/s (default 0.5).")] = None,
        camera_rate: Annotated[float | None, typer.Option(
            help="Camera frames per second; 0 turns the camera off (default 5).")] = None,
        laser_range: Annotated[float | None, typer.Option(
            help="Laser range_max, m (the paper: 5 low-range, 20 high-range; default 20).")] = None,
        laser_fov: Annotated[float | None, typer.Option(help="Laser field of view, deg (270).")] = None,
        laser_step: Annotated[float | None, typer.Option(help="Laser beam step, deg (0.5).")] = None,
        laser_rate: Annotated[float | None, typer.Option(help="Scans per second (10).")] = None,
        laser_noise: Annotated[float | None, typer.Option(
            help="Gaussian range noise sigma, m (0.01).")] = None,
        no_return: Annotated[str | None, typer.Option(
            help="How beams without a return are written: inf or max (inf).")] = None,
        odom_rate: Annotated[float | None, typer.Option(help="Odometry rate, Hz (30).")] = None,
        gt_rate: Annotated[float | None, typer.Option(help="Ground-truth rate, Hz (50).")] = None,
        image_format: Annotated[str | None, typer.Option(
            help="jpeg or png (CompressedImage) or raw (Image, mono8) (jpeg).")] = None,
        jpeg_quality: Annotated[int | None, typer.Option(help="JPEG quality 1-100 (80).")] = None,
        distortion: Annotated[str | None, typer.Option(
            help="plumb_bob k1,k2,p1,p2,k3 applied to the images (default none).")] = None,
        detections: Annotated[str | None, typer.Option(
            help="Also write recorded tag detections on /camera/detections: apriltag_msgs or "
                 "isaac_ros (ROS2 logs), apriltag_ros (ROS1 logs).")] = None,
        images: Annotated[bool, typer.Option(
            help="Write the camera images (--no-images: detections only).")] = True,
        kidnap: Annotated[float | None, typer.Option(
            help="Kidnap the robot at this time, s (ground truth jumps, odometry does not).")
        ] = None,
        config_file: Annotated[Path | None, typer.Option(
            "--config", help="YAML file of settings (nested as in --set keys).")] = None,
        settings: Annotated[list[str] | None, typer.Option(
            "--set", help="Any setting as key=value, e.g. odom.alpha3_m2_per_m=0.001 or "
            "camera.mount_yaw_deg=0 (repeatable; applied last).")] = None,
        write_maps: Annotated[Path | None, typer.Option(
            help="Also write the world's map (YAML + PGM) and tag map into this folder.")] = None,
        sample: Annotated[str | None, typer.Option(
            help=f"Regenerate a shipped sample ({_SAMPLES}, or all) with its exact "
            "settings.")] = None,
        list_all: Annotated[bool, typer.Option(
            "--list", help="List the worlds and samples and exit.")] = False,
        map_path: Annotated[Path | None, typer.Option(
            "--map", help="A world from files instead of WORLD: this map (map_server YAML), "
            "with --tags and --route (e.g. a 'tagloc plan-tags' plan to check).")] = None,
        tags_path: Annotated[Path | None, typer.Option(
            "--tags", help="With --map: the tag map whose tags the camera sees (default none).")
        ] = None,
        route: Annotated[Path | None, typer.Option(
            help="With --map: the route to drive (a log, a run folder, a TUM or CSV file, as "
            "plan-tags reads it).")] = None,
        route_source: Annotated[str, typer.Option(
            help="With --route LOG: auto, ground-truth or odometry.")] = "auto",
        force: Annotated[bool, typer.Option(help="Overwrite existing outputs.")] = False,
    ) -> None:
        """Simulate a robot run (laser, odometry, camera with AprilTags, ground truth) to a log."""

        from tagloc_cli.sim.config import SimConfig, apply_overrides, config_from_dict
        from tagloc_cli.sim.run import infer_format, write_world_maps
        from tagloc_cli.sim.samples import SAMPLES, get_sample
        from tagloc_cli.sim.worlds import WORLDS, get_world

        with user_errors():
            if list_all:
                for name in sorted(WORLDS):
                    typer.echo(f"world {name}: {get_world(name).description}")
                for s in SAMPLES.values():
                    typer.echo(f"sample {s.name} -> {s.file_name}: {s.description}")
                return
            if map_path is not None:
                if world is not None or sample is not None:
                    raise ParamError("give one of WORLD, --sample or --map, not several")
                if route is None:
                    raise ParamError("--map needs --route (the poses the robot drives)")
                world = "corridor"  # the configuration's defaults; the world is built from the files
            elif tags_path is not None or route is not None:
                raise ParamError("--tags and --route need --map (a world from files)")
            if sample is not None:
                if world is not None:
                    raise ParamError(f"give either a WORLD ({world!r}) or --sample, not both")
                names = list(SAMPLES) if sample == "all" else [get_sample(sample).name]
            else:
                names = []
                if world is None:
                    raise ParamError(f"missing WORLD; known worlds: {sorted(WORLDS)} "
                                     "(or use --sample)")
                get_world(world)
            if out_path is None and write_maps is None:
                raise ParamError("missing --out PATH (the log to write)")
            _positive("--duration", duration)
            _positive("--speed", speed)
            _positive("--camera-rate", camera_rate, allow_zero=True)
            _positive("--laser-range", laser_range)
            _positive("--laser-fov", laser_fov)
            _positive("--laser-step", laser_step)
            _positive("--laser-rate", laser_rate)
            _positive("--laser-noise", laser_noise, allow_zero=True)
            _positive("--odom-rate", odom_rate)
            _positive("--gt-rate", gt_rate)
            _positive("--kidnap", kidnap)
            if write_maps is not None and write_maps.exists() and not write_maps.is_dir():
                raise ParamError(f"--write-maps {str(write_maps)!r} is a file; expected a folder")

            def configure(base: SimConfig) -> SimConfig:
                cfg = base
                if config_file is not None:
                    check_input_file(config_file, "--config file", ParamError)
                    data = read_yaml(config_file, "--config", ParamError)
                    cfg = config_from_dict(data or {}, str(config_file), base=cfg)
                direct = {
                    "seed": seed, "duration_s": duration, "speed_mps": speed, "kidnap_s": kidnap,
                    "camera.rate_hz": camera_rate, "laser.range_max_m": laser_range,
                    "laser.fov_deg": laser_fov, "laser.step_deg": laser_step,
                    "laser.rate_hz": laser_rate, "laser.noise_std_m": laser_noise,
                    "laser.no_return": no_return, "odom.rate_hz": odom_rate,
                    "ground_truth.rate_hz": gt_rate, "camera.image_format": image_format,
                    "camera.jpeg_quality": jpeg_quality, "camera.detections": detections,
                    "camera.images": None if images else "false",
                }
                items = [f"{k}={v}" for k, v in direct.items() if v is not None]
                if distortion is not None:
                    items.append("camera.distortion=" + ",".join(
                        repr(v) for v in _parse_distortion(distortion)))
                apply_overrides(cfg, items + list(settings or []))
                return cfg

            jobs: list[tuple[SimConfig, Path]] = []
            if names:
                if out_path is None:
                    raise ParamError("--sample needs --out (a folder with --sample all)")
                one = SAMPLES[names[0]].file_name if sample != "all" else None
                if one is not None and _names_the_log(out_path, one, fmt):
                    targets = [out_path]
                else:
                    if out_path.exists() and not out_path.is_dir():
                        o = repr(str(out_path))
                        raise ParamError(
                            f"--sample all: --out {o} is a file; expected a folder (created if "
                            "missing)" if one is None else f"--sample: --out {o} is a file; "
                            f"expected a folder to write {one!r} into, or a log name")
                    targets = [out_path / SAMPLES[n].file_name for n in names]
                for n, target in zip(names, targets, strict=True):
                    cfg = configure(SAMPLES[n].config())
                    cfg.format = _sample_format(target, n, SAMPLES[n].file_name, cfg.format, fmt)
                    jobs.append((cfg, target))
            else:
                assert world is not None
                cfg = configure(SimConfig(world=world))
                if out_path is not None:
                    cfg.format = infer_format(out_path, fmt)
                    jobs.append((cfg, out_path))
            for cfg, target in jobs:
                cfg.validate()
                # a rosbag2 log is a folder: --force replaces one of only its bag's files
                check_output_path(target, force, folder=cfg.format.startswith("ros2-"))
            map_worlds = sorted({c.world for c, _ in jobs} if jobs else {world or ""})
            if write_maps is not None and map_path is not None:
                raise ParamError("--write-maps writes a built-in world's maps; with --map the "
                                 "map and tag map are files already")
            if write_maps is not None:
                for name in map_worlds:
                    for f in (f"{name}.yaml", f"{name}.pgm", f"{name}_tags.yaml"):
                        check_output_path(write_maps / f, force, "map file")
            # The world from files last: reading a route from a log takes seconds, and every
            # check above is a fraction of that (a bad option fails before the log is read).
            file_world = None
            if map_path is not None:
                assert route is not None
                file_world = _world_from_files(map_path, tags_path, route, route_source)
            for cfg, target in jobs:
                _summary(_run(cfg, target, force, file_world))
            if write_maps is not None:
                for name in map_worlds:
                    if name not in WORLDS:
                        raise SimError(f"unknown world {name!r}; known worlds: {sorted(WORLDS)}")
                    paths = write_world_maps(name, write_maps)
                    typer.echo("maps: " + ", ".join(str(p) for p in paths))
