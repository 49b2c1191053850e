"""Write an :class:`~tagloc_cli.evaluation.results.EvaluationResult` as a report folder.

The folder holds ``metrics.json`` (everything), ``errors.csv`` (one row per matched estimate with a
``run`` column), ``report.md``, ``report.html`` (self-contained: figures embedded as base64 PNG)
and the PNG figures, per run: ``errors_<run>.png`` (position and yaw error against time, as the
paper's Figs. 5-8), ``trajectory_<run>.png`` (ground truth, odometry aligned at its first pose,
estimate, tags and where tags were seen, over the map image when the run names one) and
``histogram_<run>.png``. With ``save_ground_truth``, also ``ground_truth_<run>.tum``: the ground
truth the run was measured against, one row per matched estimate at its stamp (interpolated as
the evaluation did, planar: z 0, yaw-only rotation, 12 decimals), so
``evo_ape tum ground_truth_<run>.tum RUN/trajectory.tum`` sees exactly tagloc's pairs.

The folder is built under a temporary name beside the target and renamed when complete; an
existing target is refused unless ``force``.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import OutputError, TaglocError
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
        rel = _rel_seconds(run)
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
    for run in result.runs:
        parts.append(f"<h2>{html.escape(run.name)}</h2><ul>")
        parts += [f"<li>{html.escape(k)}: {html.escape(v)}</li>" for k, v in _run_facts(run)]
        parts.append("</ul>")
        if run.evaluation is not None:
            parts.append(_html_stats(run))
        if run.judgement is not None:
            from tagloc_cli.evaluation.timeline import agreement_html

            parts.append(agreement_html(run, _html_table))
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


# --------------------------------------------------------------------------- figures


def _figure_module() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    return Figure


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()


def _rel_seconds(run: RunEvaluation) -> np.ndarray:
    """Matched stamps in seconds since the run's first estimate (the convergence time's zero)."""
    ev = run.gt_evaluation
    return (ev.stamps_ns - ev.start_ns).astype(np.float64) / 1e9


def _spans(t: np.ndarray, mask: np.ndarray) -> list[tuple[float, float]]:
    """(start, width) of the runs of ``mask``; each sample holds until the next one."""
    if t.size == 0 or not np.any(mask):
        return []
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)  # one past the last sample of the run
    t_end = np.append(t, t[-1])
    return list(zip(t[starts].tolist(), (t_end[ends] - t[starts]).tolist(), strict=True))


def figure_errors(run: RunEvaluation) -> bytes:
    Figure = _figure_module()
    ev = run.gt_evaluation
    m = run.metrics
    t = _rel_seconds(run)
    fig = Figure(figsize=(9, 5.5), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ax1.plot(t, ev.position_error_m, lw=0.9, color="tab:blue", label="position error")
    ax1.axhline(m.lost_threshold_m, color="tab:red", lw=0.7, ls=":", label="lost threshold")
    ax1.axhline(m.converge_threshold_m, color="tab:green", lw=0.7, ls=":",
                label="converge threshold")
    ax2.plot(t, ev.yaw_error_rad, lw=0.9, color="tab:orange", label="yaw error")
    if m.converge_time_s is not None:
        for ax in (ax1, ax2):
            ax.axvline(m.converge_time_s, color="tab:green", lw=0.8, ls="--")
    spans = _spans(t, np.asarray(ev.segments, dtype=object) == "tags")
    if spans:
        # Shade where the run reports tags in use (the paper's two stages). One collection of
        # rectangles: cheap even when the segment flips thousands of times.
        for ax in (ax1, ax2):
            ax.broken_barh(spans, (0, 1), transform=ax.get_xaxis_transform(), color="tab:green",
                           alpha=0.12, lw=0, label="segment 'tags'")
    ax1.set_ylabel("position error (m)")
    ax2.set_ylabel("|yaw error| (rad)")
    ax2.set_xlabel("time since first estimate (s)")
    ax1.set_title(f"{run.name}: {run.technique}, laser range {run.laser_range_label()}")
    ax1.set_ylim(bottom=0)
    ax2.set_ylim(bottom=0)
    ax1.legend(loc="upper right", fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.grid(alpha=0.3)
    return _png(fig)


def figure_histogram(run: RunEvaluation) -> bytes:
    Figure = _figure_module()
    ev = run.gt_evaluation
    fig = Figure(figsize=(9, 3.5), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    if ev.position_error_m.size:
        ax1.hist(ev.position_error_m, bins=50, color="tab:blue", alpha=0.8)
        ax2.hist(ev.yaw_error_rad, bins=50, color="tab:orange", alpha=0.8)
    ax1.set_xlabel("position error (m)")
    ax2.set_xlabel("|yaw error| (rad)")
    ax1.set_ylabel("estimates")
    ax1.set_title(f"{run.name}: error histogram")
    return _png(fig)


def _load_tags(path: str) -> tuple[list[int], np.ndarray]:
    from tagloc_cli.tagmap import load_tagmap

    tm = load_tagmap(path)
    ids = tm.ids()
    pos = np.array([tm.tags[i].position_m[:2] for i in ids], dtype=np.float64).reshape(-1, 2)
    return ids, pos


def figure_trajectory(run: RunEvaluation, warnings: list[str]) -> bytes:
    Figure = _figure_module()
    from matplotlib.transforms import Affine2D

    ev = run.evaluation
    fig = Figure(figsize=(8, 8), layout="constrained")
    empty = np.zeros((0, 3))
    ax = fig.subplots()
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    if run.map_path:
        try:
            from tagloc_cli.maps import grid_to_pixels, load_map

            occ = load_map(run.map_path)
            pixels = grid_to_pixels(occ.grid)  # row 0 = top of the picture
            w = occ.cols * occ.resolution_m
            h = occ.rows * occ.resolution_m
            im = ax.imshow(pixels, cmap="gray", vmin=0, vmax=255, origin="upper",
                           extent=(0.0, w, 0.0, h), interpolation="nearest", zorder=0)
            ox, oy, oyaw = (float(v) for v in occ.origin)
            # The grid's lower-left corner sits at the origin pose (yaw rotates about it).
            im.set_transform(Affine2D().rotate(oyaw).translate(ox, oy) + ax.transData)
            ax.set_facecolor("0.8")  # so the map's free (white) area stands out
            x0, x1, y0, y1 = occ.world_extent()
            xs.append(np.array([x0, x1]))
            ys.append(np.array([y0, y1]))
        except TaglocError as exc:
            warnings.append(f"map not drawn: {exc}")
    gt = run.ground_truth_traj.poses if run.ground_truth_traj is not None else empty
    if gt.size:
        ax.plot(gt[:, 0], gt[:, 1], color="black", lw=1.4, label="ground truth", zorder=3)
    if run.odometry_aligned is not None:
        o = run.odometry_aligned
        ax.plot(o[:, 0], o[:, 1], color="tab:gray", lw=1.0, ls="--",
                label="odometry (aligned at first pose)", zorder=2)
    if ev is not None:
        est = ev.est_aligned
        label = "estimate" if ev.align == "none" else f"estimate (aligned: {ev.align})"
    else:
        est = run.estimate.poses if run.estimate is not None else empty
        label = "estimate"
    ax.plot(est[:, 0], est[:, 1], color="tab:blue", lw=1.0, label=label, zorder=4)
    if run.n_tags is not None and run.n_tags.shape[0] == est.shape[0]:
        seen = run.n_tags > 0
        if np.any(seen):
            ax.scatter(est[seen, 0], est[seen, 1], s=6, color="tab:green", zorder=5,
                       label="tags seen")
    if run.tags_path:
        try:
            ids, pos = _load_tags(run.tags_path)
            if pos.size:
                ax.scatter(pos[:, 0], pos[:, 1], marker="s", s=40, color="tab:red", zorder=6,
                           label="tags")
                for tid, (x, y) in zip(ids, pos, strict=True):
                    ax.annotate(str(tid), (x, y), textcoords="offset points", xytext=(4, 4),
                                fontsize=8, color="tab:red", zorder=6)
                xs.append(pos[:, 0])
                ys.append(pos[:, 1])
        except TaglocError as exc:
            warnings.append(f"tag map not drawn: {exc}")
    xs += [gt[:, 0], est[:, 0]]
    ys += [gt[:, 1], est[:, 1]]
    allx = np.concatenate([a for a in xs if a.size] or [np.zeros(1)])
    ally = np.concatenate([a for a in ys if a.size] or [np.zeros(1)])
    pad = 0.05 * max(float(np.ptp(allx)), float(np.ptp(ally)), 1.0)
    ax.set_xlim(float(allx.min()) - pad, float(allx.max()) + pad)
    ax.set_ylim(float(ally.min()) - pad, float(ally.max()) + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{run.name}: trajectories")
    ax.legend(loc="best", fontsize=8)
    return _png(fig)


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

        pngs.insert(0, (f"timeline_{base}.png", figure_timeline(run, _figure_module(), _png)))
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
        (tmp / "metrics.json").write_text(
            json.dumps(_clean(doc), indent=2, allow_nan=False) + "\n", encoding="utf-8"
        )
        (tmp / "errors.csv").write_text(errors_csv(result), encoding="utf-8")
        (tmp / "report.md").write_text(report_markdown(result, figures), encoding="utf-8")
        (tmp / "report.html").write_text(report_html(result, images), encoding="utf-8")
    return out
