"""A plan's files: the tag map, the per-pose table, the blind stretches, the figure.

Beside ``TAGS.yaml`` (the tag map ``replay --tags`` reads): ``TAGS_poses.csv`` (one row per
route pose: arc length, pose, the laser's weakest direction and information, the predicted
std along it, the drift before and after), ``TAGS_stretches.csv`` (the blind stretches before
and after) and ``TAGS.png`` (the map, the route coloured by the laser's information, the
chosen tags and the poses that see them). All written to a temporary name, then renamed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli.io_utils import write_bytes_atomic, write_text_atomic
from tagloc_cli.maps import OccupancyMap
from tagloc_cli.planning.plan import PlanResult
from tagloc_cli.tagmap import save_tagmap

POSE_COLUMNS = ("s_m", "x_m", "y_m", "yaw_rad", "weakest_dir_rad", "weakest_info_per_m2",
                "yaw_info_per_rad2", "std_along_weakest_m", "drift_before_m", "drift_after_m",
                "tags_seen")
STRETCH_COLUMNS = ("start_m", "end_m", "length_m", "peak_drift_before_m", "peak_drift_after_m",
                   "tags_seen")


def side_paths(out: Path) -> dict[str, Path]:
    stem = out.with_suffix("")
    return {"poses": Path(f"{stem}_poses.csv"), "stretches": Path(f"{stem}_stretches.csv"),
            "figure": Path(f"{stem}.png")}


def poses_csv(res: PlanResult) -> str:
    ids = res.ids_by_candidate()
    lines = [",".join(POSE_COLUMNS)]
    for k in range(len(res.s_m)):
        seen = " ".join(str(ids[c]) for c in res.chosen if res.visible[k, c])
        x, y, yaw = res.poses[k]
        lines.append(f"{res.s_m[k]:.3f},{x:.4f},{y:.4f},{yaw:.5f},{res.weakest_dir_rad[k]:.5f},"
                     f"{res.weakest_info[k]:.6g},{res.yaw_info[k]:.6g},"
                     f"{res.std_along_before_m[k]:.5f},{res.drift_before_m[k]:.5f},"
                     f"{res.drift_after_m[k]:.5f},{seen}")
    return "\n".join(lines) + "\n"


def stretches_csv(res: PlanResult) -> str:
    lines = [",".join(STRETCH_COLUMNS)]
    for st in res.stretches:
        lines.append(f"{st.start_m:.2f},{st.end_m:.2f},{st.end_m - st.start_m:.2f},"
                     f"{st.peak_before_m:.4f},{st.peak_after_m:.4f},"
                     f"{' '.join(str(i) for i in st.tags_seen)}")
    return "\n".join(lines) + "\n"


def figure_png(occ: OccupancyMap, res: PlanResult, title: str) -> bytes:
    from matplotlib.colors import LogNorm

    from tagloc_cli.evaluation.figures import figure_module, png_bytes

    fig: Any = figure_module()(figsize=(10, 7))
    ax, ax2 = fig.subplots(2, 1, gridspec_kw={"height_ratios": [3, 1]})
    x0, x1, y0, y1 = occ.world_extent()
    shade = np.where(occ.occupied, 0.0, np.where(occ.free, 1.0, 0.75))
    ax.imshow(shade, origin="lower", cmap="gray", vmin=0, vmax=1, extent=(x0, x1, y0, y1),
              interpolation="nearest")
    info = np.maximum(res.weakest_info, 1e-2)
    sc = ax.scatter(res.poses[:, 0], res.poses[:, 1], c=info, s=6, cmap="viridis",
                    norm=LogNorm(vmin=1e-2, vmax=max(float(info.max()), 1.0)), zorder=3)
    fig.colorbar(sc, ax=ax, label="laser: weakest information, 1/m^2 (log)")
    for c, tid in res.ids_by_candidate().items():
        seen = np.flatnonzero(res.visible[:, c])
        xy = res.candidates.xy[c]
        for i in seen[:: max(len(seen) // 8, 1)]:
            ax.plot([res.poses[i, 0], xy[0]], [res.poses[i, 1], xy[1]], color="tab:orange",
                    lw=0.5, alpha=0.6, zorder=2)
        ax.plot(*xy, marker="s", color="tab:red", ms=6, zorder=4)
        ax.annotate(str(tid), xy, textcoords="offset points", xytext=(3, 3), fontsize=8,
                    color="tab:red")
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("x, m")
    ax.set_ylabel("y, m")
    ax2.plot(res.s_m, res.drift_before_m, label="predicted drift, laser only")
    ax2.plot(res.s_m, res.drift_after_m, label="with the planned tags")
    for st in res.stretches:
        ax2.axvspan(st.start_m, st.end_m, color="tab:red", alpha=0.1)
    ax2.set_xlabel("distance along the route, m")
    ax2.set_ylabel("std, m")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    return png_bytes(fig)


def write_plan(occ: OccupancyMap, res: PlanResult, out: Path, title: str,
               figure: bool = True) -> list[Path]:
    paths = side_paths(out)
    save_tagmap(res.tagmap, out)
    write_text_atomic(paths["poses"], poses_csv(res))
    write_text_atomic(paths["stretches"], stretches_csv(res))
    written = [out, paths["poses"], paths["stretches"]]
    if figure:
        write_bytes_atomic(paths["figure"], figure_png(occ, res, title))
        written.append(paths["figure"])
    return written


__all__ = ["POSE_COLUMNS", "STRETCH_COLUMNS", "side_paths", "write_plan"]
