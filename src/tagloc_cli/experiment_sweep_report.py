"""The sweep's report: the table (``sweep.md``) and one figure per degradation (``figures/``).

Each figure has one panel per laser range: the mean position error of each technique against
the degradation's size (line: mean over seeds; band: min to max over seeds; bars: ± one std).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from tagloc_cli.experiment import LOGS, MODES, TECHNIQUES
from tagloc_cli.io_utils import write_bytes_atomic

if TYPE_CHECKING:
    from tagloc_cli.experiment_sweep import SweepResult

_COLORS = {"amcl": "tab:gray", "fused": "tab:orange", "hybrid": "tab:blue"}
_RANGE = {"low": "Low (5 m)", "high": "High (20 m)"}


def sweep_markdown(res: SweepResult) -> str:
    from tagloc_cli.experiment_sweep import known_sweeps

    what = known_sweeps()
    lines = [f"Sweeps: mean position error over {res.seeds} seeds (± std over seeds), ratio to AMCL "
             "at the same value", ""]
    rows = res.rows()
    for sw in res.sweeps:
        lines += [f"## {sw.name}: {what[sw.name]}", ""]
        if sw.kind == "replay":
            lines += ["(replay-time: AMCL uses no tags, its runs are the same at every value)", ""]
        head = "| value | laser range |" + "".join(f" {TECHNIQUES[m]} (m) |" for m in MODES)
        head += "".join(f" {TECHNIQUES[m]} / AMCL |" for m in MODES[1:])
        lines += [head, "|" + "---|" * (2 + len(MODES) + len(MODES) - 1)]
        for laser in LOGS:
            for v in sw.values:
                cell = {r["mode"]: r for r in rows if r["sweep"] == sw.name and r["laser"] == laser
                        and r["value"] == v}
                errs = "".join(f" {cell[m]['pos_mean_m']:.3f} ± {cell[m]['pos_std_m']:.3f} |"
                               if m in cell else " - |" for m in MODES)
                ratios = "".join(f" {cell[m]['ratio_to_amcl']:.2f} |" if m in cell else " - |"
                                 for m in MODES[1:])
                lines.append(f"| {v:g} | {_RANGE[laser]} |{errs}{ratios}")
        lines.append("")
        for c in res.crossings():
            if c["sweep"] != sw.name:
                continue
            at = c["stops_beating_amcl_at"]
            text = (f"beats AMCL at every value up to {max(sw.values):g}" if at is None
                    else f"stops beating AMCL at {at:.4g}" if at > min(sw.values)
                    else f"does not beat AMCL even at {min(sw.values):g}")
            lines.append(f"- {TECHNIQUES[c['mode']]}, {_RANGE[c['laser']]}: {text}")
        lines.append("")
    cpu = sum(r.cpu_s for r in res.cases.values())
    lines.append(f"{len(res.cases)} cases in {res.wall_s:.1f} s with {res.jobs} job(s) (the cases' "
                 f"CPU time: {cpu:.1f} s)")
    return "\n".join(lines) + "\n"


def sweep_figure(res: SweepResult, name: str) -> bytes:
    import numpy as np

    from tagloc_cli.evaluation.figures import figure_module, png_bytes
    from tagloc_cli.experiment_sweep import known_sweeps

    sw = next(s for s in res.sweeps if s.name == name)
    fig = figure_module()(figsize=(10, 4.2))
    axes = fig.subplots(1, len(LOGS), sharey=True)
    for ax, laser in zip(axes, LOGS, strict=True):
        for mode in MODES:
            stats = [res.errors(sw, mode, laser, v) for v in sw.values]
            if not all(e.size for e in stats):
                continue
            x = np.array(sw.values)
            mean = np.array([e.mean() for e in stats])
            std = np.array([e.std(ddof=1) if e.size > 1 else 0.0 for e in stats])
            lo = np.array([e.min() for e in stats])
            hi = np.array([e.max() for e in stats])
            ax.fill_between(x, lo, hi, color=_COLORS[mode], alpha=0.15, linewidth=0)
            ax.errorbar(x, mean, yerr=std, color=_COLORS[mode], marker="o", ms=4, capsize=3,
                        label=TECHNIQUES[mode])
        ax.set_title(_RANGE[laser])
        ax.set_xlabel(name)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean position error (m)")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{known_sweeps()[name]}; {res.seeds} seeds (band: min - max, bars: ± std)",
                 fontsize=9)
    fig.tight_layout()
    return png_bytes(fig, dpi=110)


def write_sweep_figures(res: SweepResult, folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for sw in res.sweeps:
        path = folder / f"{sw.name}.png"
        write_bytes_atomic(path, sweep_figure(res, sw.name))
        out.append(path)
    return out


__all__ = ["sweep_figure", "sweep_markdown", "write_sweep_figures"]
