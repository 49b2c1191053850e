"""``tagloc tag-survey``: build the tag map from a log and robot poses."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich import box
from rich.table import Table
from rich.text import Text

from tagloc_cli.cli.common import check_output_path, err, out, print_warning, user_errors
from tagloc_cli.cli.detector_options import (
    DecodeSharpeningOpt,
    DetectorAliasOpt,
    DetectorOpt,
    MinMarginOpt,
    NthreadsOpt,
    QuadDecimateOpt,
    RefineEdgesOpt,
    build_detector,
    detector_settings,
)
from tagloc_cli.errors import ParamError

if TYPE_CHECKING:  # the survey (numpy, OpenCV, the log reader) is imported when the command runs
    from tagloc_cli.tags.survey.result import SurveyResult

GROUND_TRUTH = "ground-truth"  # tags.survey.poses.GROUND_TRUTH, without importing the survey

HELP = "\n\n".join([
    "Survey the AprilTags of a log into a tag map (the file 'replay --tags' reads).",
    "For every detection: the robot's pose at the image stamp (--poses ground-truth: the log's "
    "ground truth, taken to be in the map frame; --poses RUN_DIR: a 'tagloc replay' run, e.g. "
    "a laser-only one), the camera mount from the log's TF (--base-frame -> the image's "
    "frame_id), and the tag's pose from PnP give one tag pose in the map.",
    "Per tag: sightings with a large reprojection error or far from the median are dropped, "
    "positions averaged, rotations averaged on SO(3) (chordal mean), then (--refine) one joint "
    "least-squares fit of the tag pose to its corners in all images. --snap-to-map moves each "
    "tag along its normal onto the nearest wall of --map and turns it to face straight out of "
    "that wall.",
    "The tag map gets per-tag statistics (sightings, std_position_m, std_yaw_rad, "
    "mean_distance_m, snap_correction_m, warnings); a table is printed. Yaw is the direction "
    "the tag's face looks at.",
])


def register(app: typer.Typer) -> None:
    app.command("tag-survey", help=HELP)(tag_survey)


def _fmt(v: float | None, nd: int, scale: float = 1.0) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v * scale:.{nd}f}"


def result_table(result: SurveyResult) -> Table:
    snapped = any(t.snap_correction_m is not None for t in result.tags.values())
    walls = snapped or any(t.wall_offset_m is not None for t in result.tags.values())
    table = Table(title=f"Tag survey ({result.image_topic}, poses: {result.poses_kind})",
                  box=box.SIMPLE_HEAD, title_justify="left", pad_edge=False)
    names = ["id", "seen", "x, y, z (m)", "yaw°", "σ cm", "σ yaw°", "dist m"]
    if walls:
        # Snapped: how far each tag was moved onto the wall; else how far off the wall it is.
        names.append("snap cm" if snapped else "wall cm")
    names.append("warnings")
    for name in names:
        table.add_column(name, justify="left" if name in ("warnings", "x, y, z (m)")
                         else "right", no_wrap=name != "warnings")
    for tid in sorted(result.tags):
        t = result.tags[tid]
        p = t.position_m
        row = [
            str(tid), f"{t.n_used}/{t.n_sightings}", f"{p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}",
            f"{math.degrees(t.yaw_rad):.1f}", _fmt(t.std_position_m, 1, 100.0),
            _fmt(t.std_yaw_rad, 2, 180.0 / math.pi), _fmt(t.mean_distance_m, 2),
        ]
        if walls:
            row.append(_fmt(t.wall_offset_m, 1, 100.0))
        cells: list[str | Text] = list(row)
        cells.append(Text(", ".join(t.flags), style="yellow" if t.flags else ""))
        table.add_row(*cells)
    return table


def tag_survey(
    log: Annotated[
        Path, typer.Argument(help="The log (bag, rosbag2 folder, mcap).", show_default=False)
    ],
    out_path: Annotated[
        Path, typer.Option("--out", "-o", help="Tag map YAML to write.", show_default=False)
    ],
    poses: Annotated[
        str,
        typer.Option("--poses", help="Robot poses: 'ground-truth' (the log's) or a replay "
                     "RUN_DIR (its trajectory.tum)."),
    ] = GROUND_TRUTH,
    map_path: Annotated[
        Path | None,
        typer.Option("--map", help="Occupancy map YAML: wall distances, and --snap-to-map.",
                     show_default=False),
    ] = None,
    snap_to_map: Annotated[
        bool, typer.Option("--snap-to-map", help="Move each tag onto the nearest wall of --map.")
    ] = False,
    family: Annotated[str, typer.Option("--family", help="AprilTag family.")] = "tag36h11",
    backend: DetectorOpt = "apriltag",
    backend_alias: DetectorAliasOpt = None,
    quad_decimate: QuadDecimateOpt = None,
    refine_edges: RefineEdgesOpt = None,
    decode_sharpening: DecodeSharpeningOpt = None,
    nthreads: NthreadsOpt = None,
    min_decision_margin: MinMarginOpt = None,
    tag_size_m: Annotated[
        float, typer.Option("--tag-size", help="Tag size in metres (black border edge).")
    ] = 0.2,
    tag_sizes: Annotated[
        str | None,
        typer.Option("--tag-sizes", help="Sizes of particular tags: ID=M,ID=M (metres).",
                     show_default=False),
    ] = None,
    min_sightings: Annotated[
        int, typer.Option("--min-sightings", help="Warn about tags seen fewer times.")
    ] = 5,
    max_spread_m: Annotated[
        float, typer.Option("--max-spread-m", help="Warn about tags whose sightings spread "
                            "more than this (RMS, metres).")
    ] = 0.05,
    max_spread_deg: Annotated[
        float, typer.Option("--max-spread-deg", help="Warn about tags whose yaw spreads more "
                            "than this (degrees).")
    ] = 5.0,
    max_reprojection_px: Annotated[
        float, typer.Option("--max-reprojection-px", help="Drop sightings whose PnP "
                            "reprojection error (RMS px) exceeds this.")
    ] = 2.0,
    refine: Annotated[
        bool, typer.Option("--refine/--no-refine", help="Joint least-squares refinement of "
                           "each tag over the corners of all its sightings.")
    ] = True,
    image_topic: Annotated[
        str | None, typer.Option("--image-topic", help="Image topic (default: the log's).",
                                 show_default=False)
    ] = None,
    tag_source: Annotated[
        str, typer.Option("--tag-source", help="images, detections (the log's recorded "
                          "detections topic), or auto (the images, else the detections).")
    ] = "auto",
    camera_info: Annotated[
        Path | None,
        typer.Option("--camera-info", help="ROS camera calibration YAML (overrides the log's "
                     "CameraInfo).", show_default=False),
    ] = None,
    base_frame: Annotated[
        str, typer.Option("--base-frame", help="Robot frame the poses are of.")
    ] = "base_link",
    max_snap_m: Annotated[
        float, typer.Option("--max-snap-m", help="Farthest a tag is looked for a wall along "
                            "its normal (metres).")
    ] = 0.3,
    max_gap_s: Annotated[
        float, typer.Option("--max-gap", help="Largest gap (s) between pose samples an image "
                            "stamp may be interpolated across.")
    ] = 1.0,
    force: Annotated[bool, typer.Option("--force", help="Overwrite --out if it exists.")] = False,
) -> None:
    from tagloc_cli.tagmap import save_tagmap
    from tagloc_cli.tags.camera import load_camera_yaml
    from tagloc_cli.tags.families import FAMILIES
    from tagloc_cli.tags.survey.api import parse_tag_sizes, survey_tags

    with user_errors():
        if family not in FAMILIES:
            raise ParamError(f"--family {family!r} unknown; known: {sorted(FAMILIES)}")
        backend, det_options = detector_settings(backend, backend_alias, quad_decimate,
                                                 refine_edges, decode_sharpening, nthreads,
                                                 min_decision_margin)
        if tag_source not in ("auto", "images", "detections"):
            raise ParamError(f"--tag-source {tag_source!r}: expected auto, images or detections")
        if not (max_reprojection_px > 0):
            raise ParamError(f"--max-reprojection-px {max_reprojection_px!r}: expected > 0")
        if not (max_spread_deg > 0):
            raise ParamError(f"--max-spread-deg {max_spread_deg!r}: expected > 0")
        sizes = parse_tag_sizes(tag_sizes)
        check_output_path(out_path, force, "output tag map",
                          inputs=(log, poses if poses != GROUND_TRUTH else None, map_path, camera_info))
        camera = load_camera_yaml(camera_info) if camera_info is not None else None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        from tagloc_cli.tags.survey.aggregate import AggregateOptions

        with Progress(TextColumn("surveying"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), console=err, transient=True) as bar:
            task = bar.add_task("frames", total=None)

            def progress(done: int, total: int | None) -> None:
                bar.update(task, completed=done, total=total)

            result = survey_tags(
                log, poses, map_path=map_path, snap_to_map=snap_to_map, family=family,
                detector=build_detector(family, backend, det_options), tag_size_m=tag_size_m, tag_sizes_m=sizes,
                image_topic=image_topic, camera=camera, base_frame=base_frame,
                tag_source=tag_source,
                min_sightings=min_sightings, max_spread_m=max_spread_m,
                max_spread_yaw_rad=math.radians(max_spread_deg), refine=refine,
                max_gap_s=max_gap_s, max_snap_m=max_snap_m,
                aggregate=AggregateOptions(max_reprojection_px=max_reprojection_px),
                progress=progress,
            )
        for w in result.warnings:
            print_warning(w)
        for tid in sorted(result.tags):
            for w in result.tags[tid].warnings:
                print_warning(f"tag {tid}: {w}")
        save_tagmap(result.tagmap, out_path)
        out.print(result_table(result))
        err.print(
            f"{len(result.tags)} tags from {result.n_sightings} sightings in "
            f"{result.n_frames_with_detections} of {result.n_frames} frames; written to "
            f"{out_path}", markup=False, highlight=False)
