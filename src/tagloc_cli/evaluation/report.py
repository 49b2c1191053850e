"""Write an :class:`~tagloc_cli.evaluation.results.EvaluationResult` as a report folder.

The folder holds ``metrics.json`` (everything), ``errors.csv`` (one row per matched estimate with a
``run`` column), ``report.md``, ``report.html`` (self-contained: figures embedded as base64 PNG)
and the PNG figures, per run: ``errors_<run>.png`` (position and yaw error against time, as the
paper's Figs. 5-8), ``trajectory_<run>.png`` (ground truth, odometry aligned at its first pose,
estimate, tags and where tags were seen, over the map image when the run names one) and
``histogram_<run>.png`` (:mod:`~tagloc_cli.evaluation.figures`). A run judged by map agreement
(:mod:`~tagloc_cli.evaluation.judge`: with ``--map``, or without ground truth) adds
``timeline_<run>.png``, its signals and suspect segments in the report, and errors.csv then has
one row per filter update with the agreement columns (:mod:`~tagloc_cli.evaluation.timeline`); a
run without ground truth has only the trajectory figure besides. With ``save_ground_truth``, also
``ground_truth_<run>.tum``: the ground truth the run was measured against, one row per matched
estimate at its stamp (interpolated as the evaluation did, planar: z 0, yaw-only rotation, 12
decimals), so
``evo_ape tum ground_truth_<run>.tum RUN/trajectory.tum`` sees exactly tagloc's pairs. With an
onboard reference (``--reference log``), ``onboard_agreement.csv`` and a report section of their
own (:mod:`~tagloc_cli.evaluation.onboard`).

The folder is built under a temporary name beside the target and renamed when complete; an
existing target is refused unless ``force``.
"""

from __future__ import annotations

import base64
import html
import json
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import OutputError
from tagloc_cli.evaluation import onboard
from tagloc_cli.evaluation.figures import (
    figure_errors,
    figure_histogram,
    figure_trajectory,
    rel_seconds,
)
from tagloc_cli.evaluation.metrics import ErrorStats
from tagloc_cli.evaluation.results import EvaluationResult, RunEvaluation
from tagloc_cli.io_utils import atomic_path
from tagloc_cli.trajectory.tum import write_tum

ProgressFn = Callable[[str, int, int], None]

COMPARISON_COLUMNS: tuple[tuple[str, str], ...] = (
    ("run", "Run"),
    ("technique", "Technique"),
    ("laser_range", "Laser range"),
    ("position_mean_m", "Pos. error mean (m)"),
    ("yaw_mean_rad", "Yaw error mean (rad)"),
    ("position_rmse_m", "Pos. RMSE (m)"),
    ("position_max_m", "Pos. max (m)"),
    ("yaw_rmse_rad", "Yaw RMSE (rad)"),
    ("yaw_max_rad", "Yaw max (rad)"),
)


def format_cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return "-" if not math.isfinite(value) else f"{value:.3f}"
    return str(value)


def comparison_table(result: EvaluationResult) -> tuple[list[str], list[list[str]]]:
    """Header and rows (strings) of the comparison table, one row per run."""
    from tagloc_cli.evaluation.timeline import AGREEMENT_COLUMNS

    cols = COMPARISON_COLUMNS
    if any(r.judgement is not None for r in result.runs):
        cols = cols + AGREEMENT_COLUMNS
    header = [h for _, h in cols]
    rows = [[format_cell(row.get(k)) for k, _ in cols] for row in result.comparison()]
    return header, rows


def _safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "run"


def _clean(obj: Any) -> Any:
    """JSON-safe: NaN/inf to null, numpy scalars to Python."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# --------------------------------------------------------------------------- CSV


def errors_csv(result: EvaluationResult) -> str:
    """One row per matched estimate; ``time_s`` counts from the run's first estimate."""
    if any(r.judgement is not None for r in result.runs):
        from tagloc_cli.evaluation.timeline import errors_csv_judged

        return errors_csv_judged(result)
    lines = ["run,stamp_ns,time_s,position_error_m,yaw_error_rad,segment"]
    for run in result.runs:
        ev = run.evaluation
        assert ev is not None  # a run without ground truth is always judged
        st = ev.stamps_ns
        rel = rel_seconds(run)
        name = _csv_field(run.name)
        segs = [_csv_field(s) for s in ev.segments]
        for s_ns, t, pe, ye, seg in zip(
            st.tolist(), rel.tolist(), ev.position_error_m.tolist(), ev.yaw_error_rad.tolist(),
            segs, strict=True,
        ):
            lines.append(f"{name},{s_ns},{t:.9f},{pe:.9f},{ye:.9f},{seg}")
    return "\n".join(lines) + "\n"


def _csv_field(s: str) -> str:
    if any(c in s for c in ',"\n\r'):
        return '"' + s.replace('"', '""') + '"'
    return s


# --------------------------------------------------------------------------- Markdown


def _stats_rows(label: str, unit: str, s: ErrorStats) -> list[str]:
    vals = [s.mean, s.median, s.rmse, s.std, s.min, s.max]
    return [f"| {label} ({unit}) | " + " | ".join(format_cell(v) for v in vals) + f" | {s.n} |"]


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _run_stats_table(run: RunEvaluation) -> list[str]:
    m = run.metrics
    lines = ["| metric | mean | median | RMSE | std | min | max | n |",
             "|---|---|---|---|---|---|---|---|"]
    lines += _stats_rows("position error", "m", m.position_m)
    lines += _stats_rows("yaw error", "rad", m.yaw_rad)
    lines += _stats_rows(f"RPE translation, {m.rpe.delta_m:g} m", "m", m.rpe.translation)
    lines += _stats_rows(f"RPE yaw, {m.rpe.delta_m:g} m", "rad", m.rpe.yaw)
    return lines


def _run_facts(run: RunEvaluation) -> list[tuple[str, str]]:
    ev = run.evaluation
    if ev is None:
        return [("folder", run.path), ("technique", f"{run.technique} (mode {run.mode or 'unknown'})"),
                ("laser range", run.laser_range_label()), ("ground truth", run.ground_truth)]
    m = run.metrics
    conv = "never" if m.converge_time_s is None else f"{m.converge_time_s:.2f} s"
    t = ev.transform
    return [
        ("folder", run.path),
        ("technique", f"{run.technique} (mode {run.mode or 'unknown'})"),
        ("laser range", run.laser_range_label()),
        ("ground truth", run.ground_truth),
        ("matched estimates", f"{m.n_matched} of {m.n_estimates} (ground-truth gaps up to "
                              f"{ev.max_gap_s:.3g} s interpolated)"),
        ("duration", f"{m.duration_s:.2f} s"),
        ("alignment", f"{ev.align} (x {t[0]:.4f} m, y {t[1]:.4f} m, yaw {t[2]:.5f} rad)"),
        (f"time to converge (< {m.converge_threshold_m:g} m for {m.converge_hold_s:g} s)", conv),
        (f"time lost (> {m.lost_threshold_m:g} m)", f"{100.0 * _nz(m.lost_fraction):.1f} %"),
    ]


def gap_setting(value: Any) -> str:
    """The --max-gap setting in words: a number of seconds, or the automatic rule."""
    if isinstance(value, int | float):
        return f"{value:g} s"
    return "from each ground truth's rate (1.5 x its median period, at least 0.1 s)"


def _nz(v: float) -> float:
    return 0.0 if not math.isfinite(v) else v


def _segment_rows(run: RunEvaluation) -> list[list[str]]:
    rows = []
    for label, s in run.metrics.segments.items():
        rows.append([
            label, str(s.n), f"{s.duration_s:.1f}", format_cell(s.position_m.mean),
            format_cell(s.position_m.rmse), format_cell(s.position_m.max),
            format_cell(s.yaw_rad.mean), format_cell(s.yaw_rad.max),
            f"{100.0 * _nz(s.lost_fraction):.1f}",
        ])
    return rows


_SEGMENT_HEADER = ["segment", "n", "duration (s)", "pos. mean (m)", "pos. RMSE (m)",
                   "pos. max (m)", "yaw mean (rad)", "yaw max (rad)", "lost (%)"]


def _pairs_note(settings: dict[str, Any]) -> str:
    mode = settings.get("rpe_pairs")
    return f" ({mode} pairs)" if mode else ""


def report_markdown(result: EvaluationResult, figures: dict[str, list[str]]) -> str:
    s = result.settings
    lines = ["# tagloc evaluation", ""]
    lines.append(
        f"Ground truth: {s['ground_truth']}; alignment: {s['align']}; largest ground-truth gap "
        f"{gap_setting(s['max_gap_s'])}; RPE over {s['delta_m']:g} m{_pairs_note(s)}."
    )
    lines.append("")
    lines.append("## Comparison")
    lines.append("")
    header, rows = comparison_table(result)
    lines += _md_table(header, rows)
    lines.append("")
    lines += onboard.report_markdown(result.runs)
    for run in result.runs:
        lines.append(f"## {run.name}")
        lines.append("")
        lines += [f"- {k}: {v}" for k, v in _run_facts(run)]
        lines.append("")
        if run.evaluation is not None:
            lines += _run_stats_table(run)
            lines.append("")
        if run.judgement is not None:
            from tagloc_cli.evaluation.timeline import agreement_markdown

            lines += agreement_markdown(run)
        seg = _segment_rows(run) if run.evaluation is not None else []
        if seg:
            lines.append("By segment:")
            lines.append("")
            lines += _md_table(_SEGMENT_HEADER, seg)
            lines.append("")
        for w in run.warnings:
            lines.append(f"> warning: {w}")
        if run.warnings:
            lines.append("")
        for fig in figures.get(run.name, []):
            lines.append(f"![{fig}]({fig})")
            lines.append("")
    return "\n".join(lines).rstrip() + "\n"


# --------------------------------------------------------------------------- HTML


def _html_table(header: list[str], rows: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows
    )
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _html_stats(run: RunEvaluation) -> str:
    m = run.metrics
    stat_rows = []
    for label, st in (
        ("position error (m)", m.position_m), ("yaw error (rad)", m.yaw_rad),
        (f"RPE translation, {m.rpe.delta_m:g} m (m)", m.rpe.translation),
        (f"RPE yaw, {m.rpe.delta_m:g} m (rad)", m.rpe.yaw),
    ):
        stat_rows.append([label] + [format_cell(v) for v in
                                    (st.mean, st.median, st.rmse, st.std, st.min, st.max)]
                         + [str(st.n)])
    return _html_table(["metric", "mean", "median", "RMSE", "std", "min", "max", "n"], stat_rows)


def report_html(result: EvaluationResult, images: dict[str, list[tuple[str, bytes]]]) -> str:
    s = result.settings
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>tagloc evaluation</title>",
        "<style>body{font-family:sans-serif;margin:2em;max-width:1100px}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;"
        "padding:3px 8px;text-align:right}th{background:#eee}img{max-width:100%}"
        ".warn{color:#a40}</style></head><body>",
        "<h1>tagloc evaluation</h1>",
        "<p>" + html.escape(
            f"Ground truth: {s['ground_truth']}; alignment: {s['align']}; largest ground-truth "
            f"gap {gap_setting(s['max_gap_s'])}; RPE over {s['delta_m']:g} m{_pairs_note(s)}."
        ) + "</p>",
        "<h2>Comparison</h2>",
    ]
    header, rows = comparison_table(result)
    parts.append(_html_table(header, rows))
    parts.append(onboard.report_html(result.runs))
    for run in result.runs:
        parts.append(f"<h2>{html.escape(run.name)}</h2><ul>")
        parts += [f"<li>{html.escape(k)}: {html.escape(v)}</li>" for k, v in _run_facts(run)]
        parts.append("</ul>")
        if run.evaluation is not None:
            parts.append(_html_stats(run))
        if run.judgement is not None:
            from tagloc_cli.evaluation.timeline import agreement_html

            parts.append(agreement_html(run))
        seg = _segment_rows(run) if run.evaluation is not None else []
        if seg:
            parts.append("<p>By segment:</p>" + _html_table(_SEGMENT_HEADER, seg))
        for w in run.warnings:
            parts.append(f"<p class='warn'>warning: {html.escape(w)}</p>")
        for name, png in images.get(run.name, []):
            b64 = base64.b64encode(png).decode("ascii")
            parts.append(
                f"<figure><img alt='{html.escape(name)}' src='data:image/png;base64,{b64}'>"
                f"<figcaption>{html.escape(name)}</figcaption></figure>"
            )
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


# --------------------------------------------------------------------------- folder


def _matched_ground_truth(run: RunEvaluation) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    assert run.evaluation is not None
    a = run.evaluation.association
    return a.stamps_ns, a.gt_poses


def _ground_truth_header(run: RunEvaluation) -> str:
    ev = run.evaluation
    assert ev is not None
    return "\n".join([
        f"ground truth of run {run.name!r} as tagloc evaluate used it: {run.ground_truth}",
        f"interpolated at the {ev.association.n_matched} matched estimate stamps (largest gap "
        f"{ev.max_gap_s:g} s); planar: z 0, yaw-only rotation; before any alignment",
        "timestamp tx ty tz qx qy qz qw",
    ])


def _figures(run: RunEvaluation, base: str, run_warn: list[str]) -> list[tuple[str, bytes]]:
    if run.evaluation is None:
        pngs = [(f"trajectory_{base}.png", figure_trajectory(run, run_warn))]
    else:
        pngs = [
            (f"errors_{base}.png", figure_errors(run)),
            (f"trajectory_{base}.png", figure_trajectory(run, run_warn)),
            (f"histogram_{base}.png", figure_histogram(run)),
        ]
    if run.judgement is not None:
        from tagloc_cli.evaluation.timeline import figure_timeline

        pngs.insert(0, (f"timeline_{base}.png", figure_timeline(run)))
    return pngs


def write_report(
    result: EvaluationResult, out_dir: str | Path, *, force: bool = False,
    progress: ProgressFn | None = None, save_ground_truth: bool = False,
) -> Path:
    """Write the report folder atomically; returns its path. ``save_ground_truth``: each run's
    matched ground truth as ``ground_truth_<run>.tum`` (see the module docstring)."""
    out = Path(out_dir)
    if (out.exists() or out.is_symlink()) and not force:
        raise OutputError(f"report folder {str(out)!r} exists; pass --force to overwrite it")
    if out.exists() and not out.is_dir():
        raise OutputError(f"report folder {str(out)!r} exists and is not a folder")
    figures: dict[str, list[str]] = {}
    images: dict[str, list[tuple[str, bytes]]] = {}
    extra_warnings: list[str] = []
    gt_files: dict[str, str] = {}
    total = len(result.runs)
    with atomic_path(out, directory=True) as tmp:
        tmp.mkdir()
        for k, run in enumerate(result.runs):
            if progress is not None:
                progress("figures", k, total)
            base = _safe_name(run.name)
            run_warn: list[str] = []
            pngs = _figures(run, base, run_warn)
            if (ob_png := onboard.figure(run)) is not None:
                pngs.append((f"onboard_{base}.png", ob_png))
            for name, data in pngs:
                (tmp / name).write_bytes(data)
            figures[run.name] = [n for n, _ in pngs]
            images[run.name] = pngs
            if save_ground_truth and run.evaluation is not None:
                gt_files[run.name] = f"ground_truth_{base}.tum"
                write_tum(tmp / gt_files[run.name], *_matched_ground_truth(run), decimals=12,
                          header=_ground_truth_header(run))
            run.warnings.extend(w for w in run_warn if w not in run.warnings)
            extra_warnings += [f"{run.name}: {w}" for w in run_warn]
        if progress is not None:
            progress("figures", total, total)
        result.warnings.extend(w for w in extra_warnings if w not in result.warnings)
        doc = result.to_dict()
        doc["files"] = {
            "errors_csv": "errors.csv", "report_md": "report.md", "report_html": "report.html",
            "figures": figures,
        }
        if save_ground_truth:
            doc["files"]["ground_truth"] = gt_files
        doc["files"].update(onboard.write_files(result.runs, tmp))
        (tmp / "metrics.json").write_text(
            json.dumps(_clean(doc), indent=2, allow_nan=False) + "\n", encoding="utf-8"
        )
        (tmp / "errors.csv").write_text(errors_csv(result), encoding="utf-8")
        (tmp / "report.md").write_text(report_markdown(result, figures), encoding="utf-8")
        (tmp / "report.html").write_text(report_html(result, images), encoding="utf-8")
    return out
