"""The experiment's own report: Table 1 (mean ± std over seeds) and, per row, the error against
time over all seeds (median and spread), beside evaluate's report of the seed-0 runs.

``report/`` holds ``report.md``, ``report.html`` (self-contained: figures embedded), one
``errors_<mode>_<laser>.png`` per row of Table 1 and ``seed0/``, the evaluate report of the
seed-0 runs. Every run folder is named as it is after the experiment's folder is renamed into
place (``final_runs``), never by the temporary name it was written under.

The band over seeds: each seed's errors are interpolated onto one time grid (0.1 s steps over
the time every seed covers); the line is the median over seeds, the dark band the interquartile
range, the light band min to max.
"""

from __future__ import annotations

import base64
import html
import io
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from tagloc_cli.experiment import CaseResult, ExperimentResult

GRID_STEP_S = 0.1


def seed_band(cases: list[CaseResult], which: str) -> dict[str, np.ndarray]:
    """Time grid and the median, quartiles, min and max over seeds of one error series
    (``which``: ``position_error_m`` or ``yaw_error_rad``)."""
    usable = [c for c in cases if c.time_s.size > 1]
    if not usable:
        return {k: np.zeros(0) for k in ("time_s", "median", "q25", "q75", "min", "max")}
    t0 = max(float(c.time_s[0]) for c in usable)
    t1 = min(float(c.time_s[-1]) for c in usable)
    grid = np.arange(t0, t1 + GRID_STEP_S / 2, GRID_STEP_S) if t1 > t0 else np.array([t0])
    vals = np.vstack([np.interp(grid, c.time_s, getattr(c, which)) for c in usable])
    q25, med, q75 = np.percentile(vals, [25.0, 50.0, 75.0], axis=0)
    return {"time_s": grid, "median": med, "q25": q25, "q75": q75,
            "min": vals.min(axis=0), "max": vals.max(axis=0)}


def _figure(title: str, cases: list[CaseResult]) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 5.5))
    axes = fig.subplots(2, 1, sharex=True)
    for ax, which, label in ((axes[0], "position_error_m", "position error (m)"),
                             (axes[1], "yaw_error_rad", "yaw error (rad)")):
        b = seed_band(cases, which)
        ax.fill_between(b["time_s"], b["min"], b["max"], color="tab:blue", alpha=0.15,
                        linewidth=0, label="min - max")
        ax.fill_between(b["time_s"], b["q25"], b["q75"], color="tab:blue", alpha=0.35,
                        linewidth=0, label="25 - 75 %")
        ax.plot(b["time_s"], b["median"], color="tab:blue", linewidth=1.2, label="median")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0.0)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize="small")
    axes[1].set_xlabel("time since the first estimate (s)")
    fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()


def figures(exp: ExperimentResult) -> list[tuple[str, str, bytes]]:
    """(file name, caption, PNG) per row of Table 1."""
    out = []
    for row in exp.table():
        sel = [c for c in exp.cases if c.case.mode == row["mode"] and c.case.laser == row["laser"]]
        caption = (f"{row['technique']}, {row['laser_range']}: error against time over "
                   f"{len(sel)} seed(s)")
        out.append((f"errors_{row['mode']}_{row['laser']}.png", caption, _figure(caption, sel)))
    return out


def _seed0_report(exp: ExperimentResult, runs: Path, final_runs: Path, out: Path) -> None:
    from tagloc_cli.evaluation import evaluate_runs, write_report

    res = evaluate_runs(sorted(runs / c.case.name for c in exp.cases if c.case.seed == 0))
    for r in res.runs:
        r.path = str(final_runs / Path(r.path).name)
    write_report(res, out)


def _num(v: float, digits: int = 3) -> str:
    return "-" if not math.isfinite(v) else f"{v:.{digits}f}"


def _table_rows(exp: ExperimentResult) -> tuple[list[str], list[list[str]]]:
    header = ["Technique", "Laser range", "Seeds", "Pos. error (m)", "Yaw error (rad)",
              "Pos. RMSE (m)", "Pos. max (m)", "paper pos. (m)", "paper yaw (rad)"]
    rows = [[r["technique"], r["laser_range"], str(r["seeds"]),
             f"{r['pos_mean_m']:.3f} ± {r['pos_std_m']:.3f}",
             f"{r['yaw_mean_rad']:.3f} ± {r['yaw_std_rad']:.3f}", _num(r["rmse_m"]),
             _num(r["max_m"]), _num(r["paper_pos_m"], 2), _num(r["paper_yaw_rad"])]
            for r in exp.table()]
    return header, rows


def _gain_lines(exp: ExperimentResult) -> list[str]:
    from tagloc_cli.experiment import table_markdown

    return [ln[2:] for ln in table_markdown(exp).splitlines() if ln.startswith("- gain")]


def report_markdown(exp: ExperimentResult, final_runs: Path,
                    figs: list[tuple[str, str, bytes]]) -> str:
    header, rows = _table_rows(exp)
    seeds = exp.settings.get("seeds")
    lines = ["# Experiment: the paper's Table 1 on the corridor logs", "",
             f"Mean over {seeds} seed(s), ± the standard deviation over seeds; errors without "
             "alignment, against the log's ground truth.", "",
             "| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    lines += [""] + [f"- {g}" for g in _gain_lines(exp)]
    lines += ["", "## Error against time over all seeds", "",
              "Median over seeds (line), 25 - 75 % (dark band), min - max (light band).", ""]
    for name, caption, _ in figs:
        lines += [f"### {caption}", "", f"![{name}]({name})", ""]
    lines += ["## Runs", "", "evaluate's report of the seed-0 runs, with each run's figures: "
              "[seed0/report.md](seed0/report.md).", "", "| Run | Folder | Pos. mean (m) | Yaw mean (rad) |",
              "|---|---|---|---|"]
    for c in exp.cases:
        lines.append(f"| {c.case.name} | {final_runs / c.case.name} | {_num(c.pos_mean_m)} | "
                     f"{_num(c.yaw_mean_rad)} |")
    return "\n".join(lines) + "\n"


def report_html(exp: ExperimentResult, final_runs: Path, figs: list[tuple[str, str, bytes]]) -> str:
    e = html.escape
    header, rows = _table_rows(exp)

    def table(head: list[str], body: list[list[str]]) -> str:
        th = "".join(f"<th>{e(h)}</th>" for h in head)
        tr = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in body)
        return f"<table><thead><tr>{th}</tr></thead><tbody>{tr}</tbody></table>"

    parts = ["<!DOCTYPE html><html><head><meta charset='utf-8'><title>tagloc experiment</title>",
             "<style>body{font-family:sans-serif;max-width:1000px;margin:auto}table{border-collapse:"
             "collapse}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}"
             "td:first-child,td:nth-child(2),th{text-align:left}</style></head><body>",
             "<h1>Experiment: the paper's Table 1 on the corridor logs</h1>",
             f"<p>Mean over {e(str(exp.settings.get('seeds')))} seed(s), ± the standard deviation "
             "over seeds; errors without alignment, against the log's ground truth.</p>",
             table(header, rows), "<ul>" + "".join(f"<li>{e(g)}</li>" for g in _gain_lines(exp)) + "</ul>",
             "<h2>Error against time over all seeds</h2>",
             "<p>Median over seeds (line), 25 - 75 % (dark band), min - max (light band).</p>"]
    for _, caption, png in figs:
        data = base64.b64encode(png).decode("ascii")
        parts.append(f"<h3>{e(caption)}</h3><img alt='{e(caption)}' "
                     f"src='data:image/png;base64,{data}'>")
    parts.append("<h2>Runs</h2><p>evaluate's report of the seed-0 runs, with each run's figures: "
                 "seed0/report.html.</p>")
    parts.append(table(["Run", "Folder", "Pos. mean (m)", "Yaw mean (rad)"],
                       [[c.case.name, str(final_runs / c.case.name), _num(c.pos_mean_m),
                         _num(c.yaw_mean_rad)] for c in exp.cases]))
    parts.append("</body></html>\n")
    return "\n".join(parts)


def write_experiment_report(exp: ExperimentResult, runs: Path, final_runs: Path, out: Path) -> Path:
    """Write ``out`` (inside the experiment's temporary folder, which is renamed as a whole):
    ``runs`` is where the run folders are now, ``final_runs`` where they will be."""
    out.mkdir(parents=True, exist_ok=True)
    _seed0_report(exp, runs, final_runs, out / "seed0")
    figs = figures(exp)
    for name, _, png in figs:
        (out / name).write_bytes(png)
    (out / "report.md").write_text(report_markdown(exp, final_runs, figs), encoding="utf-8")
    (out / "report.html").write_text(report_html(exp, final_runs, figs), encoding="utf-8")
    return out
