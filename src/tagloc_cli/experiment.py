"""The paper's Table 1 as one command: {amcl, fused} x {low, high range} x seeds.

Each case is a replay of a shipped corridor log (``corridor_low``: 5 m laser, ``corridor_high``:
20 m laser, same trajectory) from the first ground-truth pose, evaluated against the log's
ground truth without alignment. "fused" is the paper's method (``--tag-update resample``); a
third technique, "hybrid" (tagloc's gated weighting with injection only when lost), shows what
goes beyond the paper. Cases run in worker processes (``jobs``); the same seeds give the same
numbers whatever the number of jobs. The folder's ``report/`` holds Table 1 and each row's error
against time over all seeds (:mod:`tagloc_cli.experiment_report`).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli.errors import ParamError, TaglocError
from tagloc_cli.io_utils import atomic_path

# The paper's Table 1 (Costa et al., 2023), for the side-by-side in the output.
PAPER_TABLE1 = {
    ("amcl", "low"): (0.31, 0.053),
    ("amcl", "high"): (0.28, 0.054),
    ("fused", "low"): (0.25, 0.055),
    ("fused", "high"): (0.24, 0.053),
}
MODES = ("amcl", "fused", "hybrid")
# evaluate's labels for the same runs (technique_label): one name per technique everywhere
TECHNIQUES = {"amcl": "AMCL", "fused": "Proposed (paper)", "hybrid": "Fused (hybrid)"}
LOGS = {"low": "corridor_low.bag", "high": "corridor_high.bag"}


@dataclass(frozen=True)
class Case:
    mode: str
    laser: str  # "low" | "high"
    seed: int

    @property
    def name(self) -> str:
        return f"{self.mode}_{self.laser}_s{self.seed}"


@dataclass
class CaseResult:
    case: Case
    pos_mean_m: float
    yaw_mean_rad: float
    pos_rmse_m: float
    pos_max_m: float
    wall_s: float
    realtime_factor: float
    # per matched estimate: seconds since the run's first estimate, position and yaw error
    time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    position_error_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    yaw_error_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cpu_s: float = math.nan  # the case's CPU seconds, when its runner measured them (sweeps)


@dataclass
class ExperimentResult:
    cases: list[CaseResult]
    wall_s: float
    jobs: int
    settings: dict[str, Any] = field(default_factory=dict)

    def table(self) -> list[dict[str, Any]]:
        rows = []
        for laser in ("low", "high"):
            for mode in MODES:
                sel = [c for c in self.cases if c.case.mode == mode and c.case.laser == laser]
                if not sel:
                    continue
                pos = np.array([c.pos_mean_m for c in sel])
                yaw = np.array([c.yaw_mean_rad for c in sel])
                paper = PAPER_TABLE1.get((mode, laser), (math.nan, math.nan))
                rows.append({
                    "technique": TECHNIQUES[mode],
                    "laser_range": "Low (5 m)" if laser == "low" else "High (20 m)",
                    "mode": mode, "laser": laser, "seeds": len(sel),
                    "pos_mean_m": float(pos.mean()), "pos_std_m": float(pos.std(ddof=1)) if len(sel) > 1 else 0.0,
                    "yaw_mean_rad": float(yaw.mean()),
                    "yaw_std_rad": float(yaw.std(ddof=1)) if len(sel) > 1 else 0.0,
                    "rmse_m": float(np.mean([c.pos_rmse_m for c in sel])),
                    "max_m": float(np.max([c.pos_max_m for c in sel])),
                    "paper_pos_m": paper[0], "paper_yaw_rad": paper[1],
                })
        return rows

    def gains(self) -> dict[str, float]:
        """Relative gain of fused over amcl in mean position error, per laser range."""
        out = {}
        rows = {(r["mode"], r["laser"]): r for r in self.table()}
        for laser in ("low", "high"):
            for mode in MODES[1:]:
                a, f = rows.get(("amcl", laser)), rows.get((mode, laser))
                if a and f and a["pos_mean_m"] > 0:
                    out[f"{mode}_{laser}"] = 1.0 - f["pos_mean_m"] / a["pos_mean_m"]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "settings": self.settings, "wall_s": round(self.wall_s, 2), "jobs": self.jobs,
            "table": self.table(), "gain_fused_over_amcl": self.gains(),
            "paper_gain": {"low": 1 - 0.25 / 0.31, "high": 1 - 0.24 / 0.28},
            "cases": [{"case": c.case.name, "mode": c.case.mode, "laser": c.case.laser,
                       "seed": c.case.seed, "pos_mean_m": c.pos_mean_m, "yaw_mean_rad": c.yaw_mean_rad,
                       "pos_rmse_m": c.pos_rmse_m, "pos_max_m": c.pos_max_m, "wall_s": c.wall_s,
                       "realtime_factor": c.realtime_factor} for c in self.cases],
        }


def _run_case(case: Case, sample_dir: str, maps_dir: str, runs_dir: str, extra: dict[str, Any],
              degradation: Any | None = None) -> CaseResult:
    """One case; ``degradation`` (a fusion.degrade.Degradation) applies to the fused modes."""
    from tagloc_cli.evaluation import evaluate_runs
    from tagloc_cli.mcl import AmclParams
    from tagloc_cli.params import split_overrides
    from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay, write_run

    filt, fus = split_overrides(dict(extra))
    if case.mode == "hybrid":
        fus = {**fus, "tag_update": "hybrid"}
    elif case.mode == "fused":
        fus = {**fus, "tag_update": "resample"}
    cfg = ReplayConfig(
        log_path=Path(sample_dir) / LOGS[case.laser], map_path=Path(maps_dir) / "corridor.yaml",
        mode="amcl" if case.mode == "amcl" else "fused", params=filt, fusion=fus,
        tags_path=Path(maps_dir) / "corridor_tags.yaml" if case.mode != "amcl" else None,
        seed=case.seed, initial=InitialPose("gt", source="experiment (the first ground-truth pose)"),
        degradation=degradation if case.mode != "amcl" else None)
    result = run_replay(cfg)
    out = Path(runs_dir) / case.name
    write_run(result, out, AmclParams.from_mapping(filt).to_dict())
    run = evaluate_runs([out]).runs[0]
    ev, m = run.gt_evaluation, run.metrics
    return CaseResult(case, float(m.position_m.mean), float(m.yaw_rad.mean), float(m.position_m.rmse),
                      float(m.position_m.max), result.wall_s, result.realtime_factor,
                      (ev.stamps_ns - ev.start_ns).astype(np.float64) / 1e9,
                      np.asarray(ev.position_error_m, dtype=np.float64),
                      np.asarray(ev.yaw_error_rad, dtype=np.float64))


def check_logs(sample_dir: Path) -> None:
    """The two corridor sample logs exist (a ParamError saying how to regenerate one otherwise)."""
    for name in LOGS.values():
        if not (sample_dir / name).exists():
            raise ParamError(f"sample log {str(sample_dir / name)!r} does not exist (regenerate it with "
                             f"'tagloc simulate --sample {name.split('.')[0]} --out {sample_dir}')")


def check_maps_and_params(maps_dir: Path, params: dict[str, Any] | None) -> dict[str, Any]:
    """The corridor map and tag map exist, and the extra parameters' names and values are good
    (so that a bad one fails before any worker starts); the parameters, copied."""
    from tagloc_cli.params import split_overrides

    for name in ("corridor.yaml", "corridor_tags.yaml"):
        if not (maps_dir / name).exists():
            raise ParamError(f"map {str(maps_dir / name)!r} does not exist")
    extra = dict(params or {})
    filt, fus = split_overrides(extra)
    # the values too, before any worker starts (a case would fail with the same error, later)
    from tagloc_cli.fusion import FusionParams
    from tagloc_cli.mcl import AmclParams

    AmclParams.from_mapping(filt, source="--params")
    try:
        FusionParams.from_mapping(fus)
    except ParamError as exc:
        raise ParamError(f"--params: {exc}") from None
    return extra


def worker_pool(jobs: int) -> ProcessPoolExecutor:
    """The experiment's ``jobs`` worker processes, each told its share of the cores, as batch
    workers are: a fused replay detects ahead on a second thread only with two to itself
    (``tag_detect_ahead`` auto).

    Not batch's ``worker_setup``: this pool forks the caller (Linux), and ``cv2.setNumThreads``
    in a child forked after the caller ran OpenCV's thread pool waits forever on the pool's
    copied condition variable. Batch's workers come from a forkserver or spawn, which never ran
    that pool."""
    from tagloc_cli.batch.engines.base import task_share
    from tagloc_cli.fusion.detect_ahead import set_task_cores

    return ProcessPoolExecutor(max_workers=jobs, initializer=set_task_cores,
                               initargs=(task_share(jobs),))


def run_experiment(sample_dir: Path, maps_dir: Path, out_dir: Path, *, seeds: int = 10, jobs: int = 1,
                   params: dict[str, Any] | None = None,
                   progress: Callable[[int, int, CaseResult], None] | None = None) -> ExperimentResult:
    """Run every case into ``out_dir/runs`` and return the results (``out_dir`` is written whole).

    ``progress(done, total, case_result)`` after each finished case."""
    if seeds < 1:
        raise ParamError(f"--seeds: expected at least 1, got {seeds}")
    if jobs < 1:
        raise ParamError(f"--jobs: expected at least 1, got {jobs}")
    check_logs(sample_dir)
    extra = check_maps_and_params(maps_dir, params)
    cases = [Case(m, laser, s) for laser in ("low", "high") for m in MODES for s in range(seeds)]
    t0 = time.perf_counter()
    results: list[CaseResult] = []
    with atomic_path(out_dir, directory=True) as tmp:
        runs = tmp / "runs"
        runs.mkdir(parents=True)
        if jobs == 1:
            for i, c in enumerate(cases):
                results.append(_run_case(c, str(sample_dir), str(maps_dir), str(runs), extra))
                if progress:
                    progress(i + 1, len(cases), results[-1])
        else:
            with worker_pool(jobs) as pool:
                futs = [pool.submit(_run_case, c, str(sample_dir), str(maps_dir), str(runs), extra)
                        for c in cases]
                for i, fut in enumerate(as_completed(futs)):
                    try:
                        results.append(fut.result())
                    except TaglocError:
                        raise
                    if progress:
                        progress(i + 1, len(cases), results[-1])
        order = {c.name: i for i, c in enumerate(cases)}
        results.sort(key=lambda r: order[r.case.name])
        exp = ExperimentResult(results, time.perf_counter() - t0, jobs,
                               {"seeds": seeds, "params": extra, "sample_dir": str(sample_dir),
                                "maps_dir": str(maps_dir)})
        (tmp / "experiment.json").write_text(json.dumps(exp.to_dict(), indent=2) + "\n")
        (tmp / "table1.md").write_text(table_markdown(exp))
        from tagloc_cli.experiment_report import write_experiment_report

        # The report names the run folders as they are after the rename, not inside ``tmp``.
        write_experiment_report(exp, runs, out_dir / "runs", tmp / "report")
    return exp


def _fmt(mean: float, std: float, digits: int = 3) -> str:
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if math.isfinite(std) else f"{mean:.{digits}f}"


def table_markdown(exp: ExperimentResult) -> str:
    lines = [f"Table 1 reproduced: mean over {exp.settings.get('seeds')} seeds (± std over seeds)", "",
             "| Technique | Laser range | Pos. error (m) | Yaw error (rad) | paper pos. (m) | paper yaw (rad) |",
             "|---|---|---|---|---|---|"]
    for r in exp.table():
        pp = "-" if math.isnan(r["paper_pos_m"]) else r["paper_pos_m"]
        py = "-" if math.isnan(r["paper_yaw_rad"]) else r["paper_yaw_rad"]
        lines.append(f"| {r['technique']} | {r['laser_range']} | {_fmt(r['pos_mean_m'], r['pos_std_m'])} | "
                     f"{_fmt(r['yaw_mean_rad'], r['yaw_std_rad'])} | {pp} | {py} |")
    lines.append("")
    for key, g in exp.gains().items():
        mode, laser = key.split("_")
        paper = 1 - PAPER_TABLE1[("fused", laser)][0] / PAPER_TABLE1[("amcl", laser)][0]
        extra = f" (paper: {100 * paper:.1f} %)" if mode == "fused" else ""
        lines.append(f"- gain of {TECHNIQUES[mode]} over AMCL, {laser} range: {100 * g:.1f} %{extra}")
    return "\n".join(lines) + "\n"
