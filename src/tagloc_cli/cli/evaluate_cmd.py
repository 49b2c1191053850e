"""``tagloc evaluate``: compare replay runs with ground truth and write a report folder."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Annotated

import typer
from rich import box
from rich.table import Table
from rich.text import Text

from tagloc_cli.cli.common import (
    check_output_path,
    err,
    out,
    print_table,
    print_warning,
    user_errors,
)

# Paragraphs are single lines: rich rewraps them to the terminal.
HELP = "\n\n".join([
    "Compare replay runs with ground truth, or judge them by the map without it; write metrics, "
    "tables and figures.",
    "Each estimate is matched to the ground truth interpolated at its stamp (linear in x, y; "
    "shorter arc in yaw). An estimate outside the ground truth's time range, or between two "
    "ground-truth samples more than --max-gap apart, is not matched.",
    "Ground truth (--ground-truth): by default the ground-truth topic of the log named in each "
    "run's run.json; or LOG:/topic; or a TUM file.",
    "Alignment (--align): none (default; a localizer in a known map is judged in the map "
    "frame), origin (the first matched estimate moved onto the ground truth there), or se2 "
    "(least-squares rotation and translation on x, y without scale, yaw rotated alike; equals "
    "evo's -a on planar trajectories).",
    "Without ground truth (a log with no ground-truth topic), or with --map: each filter update "
    "is judged by the run's own scans at its poses: map agreement (the share of scan end points "
    "within --agreement-dist of a wall), the cloud's spread, nav2's w_fast / w_slow and the tag "
    "fixes; suspect segments (agreement well below the run's typical level or the spread blowing "
    "up, for at least --min-suspect-s) are listed and shaded on a timeline figure.",

    "Onboard localizer (--reference log): also compare each run with the localizer the robot "
    "ran while the log was recorded (a TF map -> odom composed with the log's odom -> base, or a "
    "pose topic in the map frame such as /amcl_pose; 'tagloc inspect' lists them). Reported as "
    "agreement with the onboard localizer, not as accuracy.",
    "REPORT_DIR (--out) gets metrics.json, errors.csv, report.md, report.html and PNG figures.",
])


def register(app: typer.Typer) -> None:
    app.command("evaluate", help=HELP)(evaluate)


def evaluate(
    run_dirs: Annotated[
        list[Path],
        typer.Argument(
            help="Run folders written by 'tagloc replay --out' (or TUM estimate files).",
            show_default=False,
            metavar="RUN_DIR",
        ),
    ],
    out_dir: Annotated[
        Path, typer.Option("--out", "-o", help="Report folder to create.", show_default=False)
    ],
    ground_truth: Annotated[
        str | None,
        typer.Option(
            "--ground-truth", "-g",
            help="Ground truth: LOG:/topic, LOG, or a TUM file (default: each run's log).",
        ),
    ] = None,
    align: Annotated[
        str, typer.Option("--align", help="Alignment before measuring: none, origin or se2.")
    ] = "none",
    max_gap_s: Annotated[
        float | None,
        typer.Option(
            "--max-gap",
            help="Largest ground-truth gap (s) an estimate may be interpolated across "
            "(default: 1.5x the ground truth's median period, at least 0.1 s).",
        ),
    ] = None,
    delta_m: Annotated[
        float, typer.Option("--delta", help="Travelled distance (m) of the relative pose error.")
    ] = 1.0,
    rpe_pairs: Annotated[
        str,
        typer.Option(
            "--rpe-pairs",
            help="RPE pairs, as evo_rpe -u m forms them along the estimate's path: consecutive "
            "(evo's default: marks every --delta of path, each paired with the next) or all "
            "(evo's --all_pairs: every pose with the one closest to --delta further, within 10 %).",
        ),
    ] = "consecutive",
    converge_threshold_m: Annotated[
        float,
        typer.Option("--converge-threshold", help="Position error (m) counted as converged."),
    ] = 0.3,
    converge_hold_s: Annotated[
        float,
        typer.Option("--converge-hold", help="Seconds the error must stay below the threshold."),
    ] = 2.0,
    lost_threshold_m: Annotated[
        float, typer.Option("--lost-threshold", help="Position error (m) counted as lost.")
    ] = 1.0,
    time_offset_s: Annotated[
        float,
        typer.Option("--time-offset", help="Seconds added to the ground truth's stamps before matching "
                                           "(a ground truth on another clock)."),
    ] = 0.0,
    force: Annotated[
        bool, typer.Option("--force", help="Replace REPORT_DIR if it exists.")
    ] = False,
    save_ground_truth: Annotated[
        bool,
        typer.Option(
            "--save-ground-truth",
            help="Also write each run's ground truth as used (at the matched estimate stamps) "
            "as REPORT_DIR/ground_truth_<run>.tum, for evo or any other tool.",
        ),
    ] = False,
    reference: Annotated[
        str | None,
        typer.Option("--reference", help="'log': also measure agreement with the onboard localizer "
                                         "recorded in each run's log (the best candidate, named in "
                                         "the report)."),
    ] = None,
    reference_topic: Annotated[
        str | None,
        typer.Option("--reference-topic", help="The onboard localizer to compare with: a pose topic, "
                                               "or the TF topic for map -> odom (implies --reference "
                                               "log)."),
    ] = None,
    reference_align: Annotated[
        str | None,
        # never switched to se2 on its own: a fit would hide a run that truly disagrees
        typer.Option("--reference-align", help="Alignment before comparing with the onboard "
                                               "localizer: none, origin or se2 (default: --align's). "
                                               "A localizer more than 2 m off (median) is warned "
                                               "about as likely in another map frame; pass se2 "
                                               "to fit the frames."),
    ] = None,
    base_frame: Annotated[
        str | None,
        typer.Option("--base-frame", help="The robot's base frame in the log's TF, composed with a "
                                          "map -> odom reference (default: the base the run's "
                                          "odometry came from, in run.json; else the only "
                                          "dynamic child of odom, else the odometry topic)."),
    ] = None,
    map_path: Annotated[
        str | None,
        typer.Option("--map", help="Judge every run by map agreement against this map YAML ('run': "
                                   "each run's own map; runs without ground truth always are)."),
    ] = None,
    log_path: Annotated[
        Path | None,
        typer.Option("--log", help="The runs' log, when it has moved from where run.json says."),
    ] = None,
    tags_path: Annotated[
        Path | None,
        typer.Option("--tags", help="Tag map: check the tags the log's camera saw against each judged "
                                    "run's poses (sees what the laser cannot: a symmetric building)."),
    ] = None,
    agreement_dist_m: Annotated[
        float, typer.Option("--agreement-dist",
                            help="Distance (m) from a wall within which a scan end point agrees.")
    ] = 0.10,
    min_suspect_s: Annotated[
        float, typer.Option("--min-suspect-s", help="Shortest suspect segment (s) listed.")
    ] = 2.0,
    quiet: Annotated[
        bool, typer.Option("--quiet", "-q", help="No progress display and no table: only the "
                                                 "report folder on stdout (warnings still shown).")
    ] = False,
) -> None:
    with user_errors():
        # Refuse before the work, not after it.
        gt_file = ground_truth if ground_truth and Path(ground_truth).exists() else None
        check_output_path(out_dir, force, "report folder", folder=True,
                          inputs=(*run_dirs, gt_file, map_path))
        from tagloc_cli.evaluation.api import evaluate_runs
        from tagloc_cli.evaluation.report import comparison_table, write_report

        with contextlib.nullcontext() if quiet else err.status("evaluating...") as status:

            def progress(stage: str, done: int, total: int) -> None:
                if status is not None:
                    status.update(f"{stage} {done}/{total}")

            result = evaluate_runs(
                run_dirs, ground_truth=ground_truth, align=align, max_gap_s=max_gap_s,
                delta_m=delta_m, converge_threshold_m=converge_threshold_m,
                converge_hold_s=converge_hold_s, lost_threshold_m=lost_threshold_m,
                time_offset_s=time_offset_s, progress=progress, rpe_pairs=rpe_pairs,
                reference=reference, reference_topic=reference_topic, base_frame=base_frame,
                reference_align=reference_align,
                map_path=map_path, log_path=log_path, agreement_dist_m=agreement_dist_m,
                min_suspect_s=min_suspect_s, tags_path=tags_path,
            )
            write_report(result, out_dir, force=force, progress=progress,
                         save_ground_truth=save_ground_truth)
        for w in result.warnings:
            print_warning(w)
        if quiet:
            out.print(str(out_dir), markup=False, highlight=False, soft_wrap=True)
            return
        # Compact for an 80-column terminal: units in the title, two-line number headers.
        _, rows = comparison_table(result)
        table = Table(title="Evaluation (position m, yaw rad)", box=box.SIMPLE_HEAD,
                      collapse_padding=True, pad_edge=False)
        longest = max((len(r[0]) for r in rows), default=3)
        table.add_column("run", overflow="fold", min_width=min(longest, 18))
        table.add_column("technique", no_wrap=True)
        table.add_column("laser", no_wrap=True)
        # A sparse ground truth leaves estimates unmatched: the errors describe only the matched
        # ones, so their count is a column (only when some run has any unmatched).
        matched = [_matched(r) for r in result.runs]
        partial = any(m is not None and m[0] < m[1] for m in matched)
        if partial:
            table.add_column("matched", justify="right", no_wrap=True)
        heads = ["pos\nmean", "yaw\nmean", "pos\nRMSE", "pos\nmax", "yaw\nRMSE", "yaw\nmax"]
        if any(r.judgement is not None for r in result.runs):
            heads += ["agree\nmean", "agree\np10", "susp.\nshare", "rank\nerr", "rank\nagree"]
        for h in heads:
            table.add_column(h, justify="right", no_wrap=True)
        for r, m in zip(rows, matched, strict=True):
            count = ["-" if m is None else f"{m[0]}/{m[1]}"] if partial else []
            r = [*r[:2], r[2].replace("(", "").replace(")", ""), *count, *r[3:]]
            table.add_row(*(Text(c) for c in r))
        print_table(table)
        _print_onboard(result)
        err.print(f"report written to {out_dir}", markup=False, highlight=False)


def _matched(run: object) -> tuple[int, int] | None:
    """(matched, estimates) of a run evaluated against ground truth; None for one judged alone."""
    ev = getattr(run, "evaluation", None)
    if ev is None:
        return None
    a = ev.association
    return a.n_matched, a.n_estimates


def _print_onboard(result: object) -> None:
    from tagloc_cli.evaluation.onboard import TITLE, summary_rows

    header, rows = summary_rows(getattr(result, "runs", []))
    if not rows:
        return
    table = Table(title=TITLE, box=box.SIMPLE_HEAD, collapse_padding=True, pad_edge=False)
    keep = [0, *range(2, len(header))]  # the reference's long description goes below the table
    for k in keep:
        table.add_column(header[k], justify="left" if k == 0 else "right", overflow="fold")
    for r in rows:
        table.add_row(*(Text(r[k]) for k in keep))
    print_table(table)
    for r in rows:
        err.print(f"{r[0]}: onboard reference {r[1]}", markup=False, highlight=False)
