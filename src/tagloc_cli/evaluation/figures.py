"""The evaluation report's figures (PNG bytes): error vs time, error histogram, trajectories on
the map. The timeline of map agreement is :mod:`tagloc_cli.evaluation.timeline`'s."""

from __future__ import annotations

import io
from typing import Any

import numpy as np

from tagloc_cli.errors import TaglocError
from tagloc_cli.evaluation.results import RunEvaluation


def figure_module() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    return Figure


def png_bytes(fig: Any, dpi: int = 100) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def rel_seconds(run: RunEvaluation) -> np.ndarray:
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
    Figure = figure_module()
    ev = run.gt_evaluation
    m = run.metrics
    t = rel_seconds(run)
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
    return png_bytes(fig)


def figure_histogram(run: RunEvaluation) -> bytes:
    Figure = figure_module()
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
    return png_bytes(fig)


def _load_tags(path: str) -> tuple[list[int], np.ndarray]:
    from tagloc_cli.tagmap import load_tagmap

    tm = load_tagmap(path)
    ids = tm.ids()
    pos = np.array([tm.tags[i].position_m[:2] for i in ids], dtype=np.float64).reshape(-1, 2)
    return ids, pos


def figure_trajectory(run: RunEvaluation, warnings: list[str]) -> bytes:
    Figure = figure_module()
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
    return png_bytes(fig)
