"""``tagloc calibrate-odometry``: fit AMCL's motion noise (alpha1..alpha5) to a log's ground truth."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich import box
from rich.table import Table

from tagloc_cli.cli.common import check_output_path, err, print_warning, user_errors
from tagloc_cli.errors import ParamError
from tagloc_cli.io_utils import atomic_path

if TYPE_CHECKING:  # the calibration (numpy, the log reader) is imported when the command runs
    from tagloc_cli.calibrate import OdometryCalibration

HELP = "\n\n".join([
    "Fit the motion model's noise (nav2's alpha1..alpha5) to a log with ground truth, and write "
    "an AMCL parameters file that 'tagloc replay --params' (and nav2) read.",
    "The odometry is cut into the increments the filter's gate would make (update_min_d, "
    "update_min_a: calibrate with the values you replay with), each compared with the ground "
    "truth's increment over the same time, and the alphas are the maximum-likelihood variances "
    "of nav2's noise formulas. Systematic errors (wheel radius, track width) count as noise; "
    "their means are shown. Increments far beyond the fit (ground-truth glitches, a kidnap) "
    "are left out and counted. A log without an odometry topic is read from TF odom -> base, "
    "as the replay reads it.",
    "Drift check: systematic errors add up over consecutive increments faster than nav2's "
    "independent noise predicts; --inflate auto (the default) scales the alphas until the "
    "predicted yaw and distance drift over 10 increments in a row covers the observed one.",
    "Ground truth from a TUM file instead (--ground-truth FILE.tum, stamps on the log's clock or "
    "shifted by --time-offset); its frame does not matter, each increment is compared in the "
    "robot's frame. --start / --end fit only part of the log (seconds from its first odometry "
    "message), so that the rest is held out for a replay that checks the alphas.",
    "The gate, motion model and topics may come from --params (a tagloc or nav2 parameters "
    "file); options override it. Without --out the parameters file goes to stdout.",
])


def register(app: typer.Typer) -> None:
    app.command("calibrate-odometry", help=HELP)(calibrate)


def _fmt(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{v:.3g}"


def result_table(cal: OdometryCalibration) -> Table:
    from tagloc_cli.mcl.params import AmclParams

    defaults = AmclParams()
    table = Table(title=f"Motion noise of {cal.odom_topic} ({cal.model}, gate {cal.update_min_d:g} m / "
                  f"{cal.update_min_a:g} rad)", box=box.SIMPLE_HEAD, title_justify="left",
                  pad_edge=False)
    for name in ("parameter", "fitted", "written", "nav2 default"):
        table.add_column(name, justify="left" if name == "parameter" else "right")
    written = cal.params()
    for k, value in enumerate(cal.fit.alphas, start=1):
        name = f"alpha{k}"
        if cal.model == "differential" and k == 5:
            continue
        table.add_row(name, _fmt(float(value)) if cal.fit.observed[k - 1] else "not excited",
                      _fmt(written[name]) if name in written else "-",
                      f"{getattr(defaults, name):g}")
    return table


def _error_lines(cal: OdometryCalibration) -> list[str]:
    from tagloc_cli.mcl.motion_fit import COMPONENTS

    f = cal.fit
    parts = []
    for name, mean, rms in zip(COMPONENTS[cal.model], f.mean_error, f.rms_error, strict=True):
        parts.append(f"{name} mean {mean:+.4f} rms {rms:.4f}")
    within = "-" if not math.isfinite(f.within_2sigma) else f"{100 * f.within_2sigma:.1f} %"
    window = "" if cal.start_s is None and cal.end_s is None else f" in {cal.window_text()}"
    lines = [
        f"{f.n_increments} increments{window} ({cal.distance_m:.1f} m, {math.degrees(cal.rotation_rad):.0f} deg of "
        f"odometry); left out: {f.n_outliers} outliers, {cal.n_left_out_gaps} outside the ground truth "
        "or in its gaps over --max-gap, "
        f"{cal.n_left_out_jumps} odometry jumps",
        "increment errors (truth - odometry): " + "; ".join(parts),
        f"errors within 2 sigma of the fit: {within} (95.4 % for Gaussian errors)",
    ]
    d = cal.drift
    if d is None:
        lines.append("drift check: too few runs of consecutive increments")
    else:
        lines.append(f"drift check over {d.window} increments in a row ({d.n_windows} windows): observed / "
                     f"predicted yaw {d.yaw_ratio:.2f}, distance {d.distance_ratio:.2f}; written alphas = "
                     f"fitted x {cal.inflate:.3g}")
    return lines


def calibrate(
    log: Annotated[Path, typer.Argument(help="ROS1 .bag, rosbag2 folder or .mcap with odometry and ground "
                                             "truth.")],
    out_path: Annotated[Path | None, typer.Option(
        "--out", "-o", help="Parameters file (YAML) to write; default: print it on stdout.")] = None,
    params_file: Annotated[Path | None, typer.Option(
        "--params", help="Parameters file (tagloc or nav2) for the gate and motion model.")] = None,
    robot_model_type: Annotated[str | None, typer.Option(
        "--robot-model-type", help="nav2_amcl::DifferentialMotionModel or nav2_amcl::OmniMotionModel "
                                   "(default: from --params, else differential).")] = None,
    update_min_d: Annotated[float | None, typer.Option(
        "--update-min-d", help="Gate distance (m) of the increments (default: from --params, else 0.25).")] = None,
    update_min_a: Annotated[float | None, typer.Option(
        "--update-min-a", help="Gate angle (rad) of the increments (default: from --params, else 0.2).")] = None,
    odom_topic: Annotated[str | None, typer.Option("--odom-topic", help="Odometry topic (default: detected).")] = None,
    ground_truth_topic: Annotated[str | None, typer.Option(
        "--ground-truth-topic", help="Ground-truth topic (default: detected).")] = None,
    ground_truth: Annotated[Path | None, typer.Option(
        "--ground-truth", help="Ground truth from a TUM file (t x y z qx qy qz qw) instead of a topic of the "
                               "log.")] = None,
    odom_frame: Annotated[str, typer.Option(
        "--odom-frame", help="Without an odom topic, odometry is the TF from this frame to the base "
                             "(nav2's odom_frame_id; as replay).")] = "odom",
    base_frame: Annotated[str | None, typer.Option(
        "--base-frame", help="Robot base frame, for odometry from TF when the odometry frame has several "
                             "dynamic children (nav2's base_frame_id; as replay).")] = None,
    time_offset_s: Annotated[float, typer.Option(
        "--time-offset", help="Seconds added to the ground truth's stamps (a ground truth on another "
                              "clock; as evaluate).")] = 0.0,
    start_s: Annotated[float | None, typer.Option(
        "--start", help="Fit only the odometry from this many seconds after the log's first odometry "
                        "message (hold the rest out).")] = None,
    end_s: Annotated[float | None, typer.Option(
        "--end", help="Fit only the odometry up to this many seconds after the log's first odometry "
                      "message.")] = None,
    max_gap_s: Annotated[float, typer.Option(
        "--max-gap", help="Largest ground-truth gap (s) an increment end may be interpolated across.")] = 0.2,
    inflate: Annotated[str, typer.Option(
        "--inflate", help="Multiply the fitted alphas by this number; 'auto': by the drift check's factor "
                          "(the noise then covers the drift seen over 10 increments in a row).")] = "auto",
    outlier_sigmas: Annotated[float, typer.Option(
        "--outlier-sigmas", help="Leave out increments with an error beyond this many sigma of the first fit.")] = 6.0,
    json_out: Annotated[bool, typer.Option("--json", help="Print the whole result as JSON on stdout.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Overwrite --out if it exists.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress or summary on stderr.")] = False,
) -> None:
    from tagloc_cli.calibrate import calibrate_odometry

    with user_errors():
        # Refused before the log is read.
        if ground_truth is not None and ground_truth_topic:
            raise ParamError(f"--ground-truth {str(ground_truth)!r} and --ground-truth-topic "
                             f"{ground_truth_topic!r}: expected one of them (a TUM file, or a topic of the log)")
        if ground_truth is not None and not ground_truth.is_file():
            raise ParamError(f"--ground-truth {str(ground_truth)!r}: no such file; expected a TUM file "
                             "(t x y z qx qy qz qw)")
        base: dict[str, Any] = {}
        if params_file is not None:
            from tagloc_cli.params import load_filter_params

            base = load_filter_params(params_file)[0].to_dict()
        model = robot_model_type or base.get("robot_model_type", "nav2_amcl::DifferentialMotionModel")
        d = update_min_d if update_min_d is not None else float(base.get("update_min_d", 0.25))
        a = update_min_a if update_min_a is not None else float(base.get("update_min_a", 0.2))
        if out_path is not None:
            check_output_path(out_path, force, "output parameters file", inputs=(log,))
        factor: float | str = "auto"
        if inflate != "auto":
            try:
                factor = float(inflate)
            except ValueError:
                raise ParamError(f"--inflate {inflate!r}: expected a number > 0 or 'auto'") from None
            if not (math.isfinite(factor) and factor > 0):
                raise ParamError(f"--inflate {inflate!r}: expected a number > 0 or 'auto'")
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        with Progress(TextColumn("reading odometry and ground truth"), BarColumn(),
                      TextColumn("{task.description}"), TimeElapsedColumn(),
                      console=err, transient=True, disable=quiet) as bar:
            task = bar.add_task("", total=None)

            def progress(done_s: float, total_s: float) -> None:
                bar.update(task, completed=done_s, total=total_s,
                           description=f"{done_s:.0f}/{total_s:.0f} s of log")

            cal = calibrate_odometry(
                log, robot_model_type=model, update_min_d=d, update_min_a=a, odom_topic=odom_topic,
                ground_truth_topic=ground_truth_topic, ground_truth=ground_truth, odom_frame=odom_frame,
                base_frame=base_frame, time_offset_s=time_offset_s, start_s=start_s, end_s=end_s,
                max_gap_s=max_gap_s, inflate=factor,
                outlier_sigmas=outlier_sigmas, progress=progress)
        for w in cal.warnings:
            print_warning(w)
        if out_path is not None:
            with atomic_path(out_path) as tmp:
                tmp.write_text(cal.to_yaml(), encoding="utf-8")
        if json_out:
            typer.echo(json.dumps(cal.to_dict(), indent=2))
        elif out_path is None:
            typer.echo(cal.to_yaml(), nl=False)
        if not quiet:
            err.print(result_table(cal))
            for line in _error_lines(cal):
                err.print(line, markup=False, highlight=False)
            if out_path is not None:
                err.print(f"written to {out_path}", markup=False, highlight=False)
