"""The report's parts for map agreement: the timeline figure (error against ground truth when there
is one, agreement, spread, tag events, suspect segments shaded, on one time axis), the per-run
sections of report.md / report.html, and errors.csv with one row per filter update.
"""

from __future__ import annotations

import html
import math

import numpy as np

from tagloc_cli.evaluation.figures import figure_module, png_bytes

# report imports this module only inside its functions: no cycle
from tagloc_cli.evaluation.report import _csv_field, _html_table, _md_table
from tagloc_cli.evaluation.results import EvaluationResult, RunEvaluation

#: errors.csv's columns when map agreement was computed (one row per filter update).
JUDGED_CSV_HEADER = ("run,stamp_ns,time_s,position_error_m,yaw_error_rad,segment,agreement,"
                     "mean_end_point_dist_m,n_end_points,spread_m,spread_yaw_rad,n_particles,"
                     "w_fast_w_slow,suspect")

#: The comparison table's columns added by map agreement (key, header).
AGREEMENT_COLUMNS: tuple[tuple[str, str], ...] = (
    ("agreement_mean", "Agreement mean"),
    ("agreement_p10", "Agreement p10"),
    ("suspect_share", "Suspect share"),
    ("rank_error", "Rank (error)"),
    ("rank_agreement", "Rank (agreement)"),
)


def _f(v: float, fmt: str = ".6f") -> str:
    return "" if v is None or not math.isfinite(v) else format(v, fmt)


def _gt_errors(run: RunEvaluation, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Position / yaw error and segment per update (NaN / "" where not matched)."""
    k = stamps_ns.size
    pe, ye, seg = np.full(k, np.nan), np.full(k, np.nan), [""] * k
    ev = run.evaluation
    if ev is None:
        return pe, ye, seg
    at = np.searchsorted(stamps_ns, ev.stamps_ns)
    ok = (at < k) & (stamps_ns[np.minimum(at, k - 1)] == ev.stamps_ns)
    pe[at[ok]] = ev.position_error_m[ok]
    ye[at[ok]] = ev.yaw_error_rad[ok]
    for i, s in zip(at[ok].tolist(), np.asarray(ev.segments, dtype=object)[ok].tolist(), strict=True):
        seg[i] = s
    return pe, ye, seg


def errors_csv_judged(result: EvaluationResult) -> str:
    """errors.csv with one row per filter update of each judged run (ground-truth errors empty
    where there is none), and the matched estimates of runs judged by ground truth alone."""
    lines = [JUDGED_CSV_HEADER]
    for run in result.runs:
        name = _csv_field(run.name)
        j = run.judgement
        if j is None:
            ev = run.evaluation
            assert ev is not None
            rel = (ev.stamps_ns - ev.start_ns) / 1e9
            for s_ns, t, pe, ye, sg in zip(ev.stamps_ns.tolist(), rel.tolist(), ev.position_error_m.tolist(),
                                           ev.yaw_error_rad.tolist(), ev.segments, strict=True):
                lines.append(f"{name},{s_ns},{t:.9f},{pe:.9f},{ye:.9f},{_csv_field(sg)},,,,,,,,")
            continue
        st = j.stamps_ns
        rel = (st - st[0]) / 1e9
        pe, ye, seg = _gt_errors(run, st)
        sus = j.in_suspect
        for i in range(st.size):
            lines.append(",".join([
                name, str(int(st[i])), f"{rel[i]:.9f}", _f(pe[i], ".9f"), _f(ye[i], ".9f"),
                _csv_field(seg[i]), _f(j.agreement[i]), _f(j.mean_dist_m[i]), str(int(j.n_end_points[i])),
                _f(j.spread_m[i]), _f(j.spread_yaw_rad[i]), str(int(j.n_particles[i])),
                _f(j.w_ratio[i], ".6g"), "1" if sus[i] else "0",
            ]))
    return "\n".join(lines) + "\n"


def _summary_rows(run: RunEvaluation) -> list[list[str]]:
    j = run.judgement
    sm = j.summary()
    thr = j.rule.agreement_threshold

    def row(label: str, s: dict[str, float], fmt: str = ".3f", share: bool = False) -> list[str]:
        sh = _f(100.0 * s["share_below"], ".1f") if share and "share_below" in s else "-"
        return [label, _f(s["mean"], fmt) or "-", _f(s["median"], fmt) or "-",
                _f(s["p10"], fmt) or "-", _f(s["min"], fmt) or "-", sh]

    return [
        row(f"agreement (share within {j.agreement_dist_m:g} m)", sm["agreement"], share=math.isfinite(thr)),
        row("mean end-point distance (m)", sm["mean_end_point_distance_m"]),
        row("spread, position (m)", sm["spread_m"]),
        row("spread, yaw (rad)", sm["spread_yaw_rad"]),
        row("particles", sm["n_particles"], ".0f"),
        row("w_fast / w_slow", sm["w_fast_w_slow"]),
    ]


_SUMMARY_HEADER = ["signal", "mean", "median", "p10", "min", "% time below threshold"]
_SUSPECT_HEADER = ["start (s)", "end (s)", "duration (s)", "signals", "evidence"]


def _suspect_rows(run: RunEvaluation) -> list[list[str]]:
    j = run.judgement
    return [[f"{s.start_s:.1f}", f"{s.end_s:.1f}", f"{s.duration_s:.1f}", ", ".join(s.signals),
             s.evidence(j.rule)] for s in j.suspects]


def _facts(run: RunEvaluation) -> list[str]:
    j = run.judgement
    sm = j.summary()
    r = j.rule
    tags = sm["tag_fixes"]
    out = [
        f"map agreement against {j.map_path} (scans of {j.log_path})",
        f"suspect rule: agreement below {r.agreement_threshold:.3f} (typical {r.typical_agreement:.3f}, "
        f"MAD-sigma {r.agreement_sigma:.3f}) or spread above {r.spread_threshold_m:.2f} m (typical "
        f"{r.typical_spread_m:.2f} m), for at least {j.min_suspect_s:g} s",
        f"time in suspect segments: {sm['suspect_s']:.1f} s ({100.0 * _nz(sm['suspect_share']):.1f} %)",
    ]
    if tc := j.tag_check:
        c = tc.counts()
        out.append(f"tags seen ({tc.tags_path}): {c['fixes']} frames gave a fix, {c['disagree']} "
                   "disagreed with the run's pose")
    if len(j.tags):
        inn = sm["tag_innovation_m"]
        out.append(f"tag fixes: {tags['accepted']} accepted, {tags['rejected']} rejected, "
                   f"{tags['injected']} injected; innovation mean {inn['mean']:.3f} m, max "
                   f"{float(np.max(j.tags.innovation_m)):.3f} m")
    return out


def _nz(v: float) -> float:
    return 0.0 if not math.isfinite(v) else v


def agreement_markdown(run: RunEvaluation) -> list[str]:
    lines = ["Map agreement (no ground truth needed):", ""]
    lines += [f"- {f}" for f in _facts(run)]
    lines += ["", *_md_table(_SUMMARY_HEADER, _summary_rows(run)), ""]
    sus = _suspect_rows(run)
    if sus:
        lines += ["Suspect segments:", "", *_md_table(_SUSPECT_HEADER, sus), ""]
    else:
        lines += ["No suspect segment.", ""]
    return lines


def agreement_html(run: RunEvaluation) -> str:
    parts = ["<p>Map agreement (no ground truth needed):</p><ul>"]
    parts += [f"<li>{html.escape(f)}</li>" for f in _facts(run)]
    parts.append("</ul>")
    parts.append(_html_table(_SUMMARY_HEADER, _summary_rows(run)))
    sus = _suspect_rows(run)
    parts.append("<p>Suspect segments:</p>" + _html_table(_SUSPECT_HEADER, sus) if sus
                 else "<p>No suspect segment.</p>")
    return "\n".join(parts)


def figure_timeline(run: RunEvaluation) -> bytes:
    """Error (with ground truth), agreement, spread and tag events on one time axis; suspect
    segments shaded."""
    figure = figure_module()
    j = run.judgement
    st = j.stamps_ns
    t = (st - st[0]) / 1e9
    has_gt = run.evaluation is not None
    tc = j.tag_check
    has_tags = len(j.tags) > 0 or (tc is not None and tc.stamps_ns.size > 0)
    n = 3 + int(has_gt) + int(has_tags)
    fig = figure(figsize=(10, 1.9 * n + 0.6), layout="constrained")
    axes = list(np.atleast_1d(fig.subplots(n, 1, sharex=True)))
    k = 0
    if has_gt:
        pe, _, _ = _gt_errors(run, st)
        axes[0].plot(t, pe, lw=0.9, color="tab:blue")
        axes[0].set_ylabel("position\nerror (m)")
        axes[0].set_ylim(bottom=0)
        k = 1
    a_ax, d_ax, s_ax = axes[k], axes[k + 1], axes[k + 2]
    a_ax.plot(t, j.agreement, lw=0.9, color="tab:green")
    if math.isfinite(j.rule.agreement_threshold):
        a_ax.axhline(j.rule.agreement_threshold, color="tab:red", lw=0.7, ls=":", label="suspect below")
        a_ax.legend(loc="lower right", fontsize=8)
    a_ax.set_ylim(0, 1.02)
    a_ax.set_ylabel(f"agreement\n(< {j.agreement_dist_m:g} m)")
    d_ax.plot(t, j.mean_dist_m, lw=0.9, color="tab:olive")
    d_ax.set_ylabel("mean end-point\ndistance (m)")
    d_ax.set_ylim(bottom=0)
    s_ax.plot(t, j.spread_m, lw=0.9, color="tab:purple")
    s_ax.axhline(j.rule.spread_threshold_m, color="tab:red", lw=0.7, ls=":")
    s_ax.set_yscale("log")
    s_ax.set_ylabel("spread (m)")
    if has_tags:
        e_ax = axes[k + 3]
        te = (j.tags.stamps_ns - st[0]) / 1e9
        kinds = np.asarray(j.tags.kind, dtype=object)
        for kind, color, marker in (("accepted", "tab:green", "o"), ("rejected", "tab:red", "x"),
                                    ("injected", "tab:orange", "^")):
            m = kinds == kind
            if m.any():
                e_ax.scatter(te[m], j.tags.innovation_m[m], s=12, color=color, marker=marker, label=kind)
        if tc is not None and tc.stamps_ns.size:
            tt = (tc.stamps_ns - st[0]) / 1e9
            for m, color, label in ((~tc.disagree, "tab:blue", "tag seen, agrees"),
                                    (tc.disagree, "tab:red", "tag seen, disagrees")):
                if m.any():
                    e_ax.scatter(tt[m], tc.offset_m[m], s=10, color=color, marker="s", label=label)
        e_ax.set_ylabel("tag fix vs\npose (m)")
        e_ax.set_yscale("symlog", linthresh=0.1)
        e_ax.legend(loc="upper right", fontsize=8)
    spans = [(s.start_s, s.duration_s) for s in j.suspects]
    for ax in axes:
        if spans:
            ax.broken_barh(spans, (0, 1), transform=ax.get_xaxis_transform(), color="tab:red",
                           alpha=0.15, lw=0)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time since first update (s)")
    axes[0].set_title(f"{run.name}: timeline ({len(j.suspects)} suspect segment(s) shaded)")
    return bytes(png_bytes(fig))
