"""Evaluate replay runs against ground truth: the library entry points behind ``tagloc evaluate``.

``evaluate_runs(run_dirs, ground_truth=None, align="none", ...)`` reads each run folder (see the
run folder spec: ``trajectory.csv`` / ``trajectory.tum``, ``odometry.tum``, ``run.json``), finds its
ground truth, associates, aligns and computes the metrics, and returns an
:class:`EvaluationResult`; :func:`tagloc_cli.evaluation.report.write_report` turns it into files.

Ground truth (``ground_truth``):

- ``None``: the ground-truth role of the log named in each run's ``run.json`` (topic from
  ``run.json`` ``topics.ground_truth``, else the log reader's role detection);
- ``"LOG:/topic"``: that topic of that log (``"LOG"`` alone: the log's ground-truth role);
- a TUM file path, or a :class:`~tagloc_cli.trajectory.Trajectory`.

Alignment (``align``): ``"none"`` (default: localization in a known map is judged in the map
frame), ``"origin"`` (the first matched estimate moved onto the ground truth there) or ``"se2"``
(least-squares rotation + translation, no scale; equals evo ``-a`` on planar trajectories). See
:mod:`tagloc_cli.evaluation.alignment`.

A run argument may also be a TUM file (the estimate alone; then ``ground_truth`` is required).
The estimate is read from ``trajectory.csv`` when present (it carries the segment and tag
columns), else from ``trajectory.tum``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry
from tagloc_cli.errors import EvaluationError, TaglocError
from tagloc_cli.evaluation.alignment import ALIGN_MODES, alignment_transform, apply_transform
from tagloc_cli.evaluation.association import Association, associate, auto_max_gap_s, interpolate_poses
from tagloc_cli.evaluation.metrics import (
    TrajectoryMetrics,
    compute_metrics,
    position_errors,
    travelled_distance,
    yaw_errors,
)
from tagloc_cli.trajectory import NS_PER_S, RunTable, Trajectory, read_run_csv, read_tum, sort_by_stamp

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: progress(stage, done, total)
ProgressFn = Callable[[str, int, int], None]

LOW_RANGE_MAX_M = 8.0
_LOG_SUFFIXES = (".bag", ".mcap", ".db3")


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class TrajectoryEvaluation:
    """One estimate against one ground truth: association, alignment, per-estimate errors."""

    association: Association
    align: str
    transform: F64  # SE(2) [tx, ty, theta]: aligned = T ∘ estimate
    est_aligned: F64  # (N, 3) every estimate, aligned
    matched_est: F64  # (M, 3) matched estimates, aligned
    position_error_m: F64  # (M,)
    yaw_error_rad: F64  # (M,)
    segments: list[str]  # (M,) segment label per matched estimate ("" when none)
    metrics: TrajectoryMetrics
    start_ns: int  # stamp of the first estimate (matched or not): time zero of the run
    max_gap_s: float = 0.1  # the largest ground-truth gap interpolated across (given, or automatic)

    @property
    def stamps_ns(self) -> I64:
        return self.association.stamps_ns


@dataclass
class RunEvaluation:
    name: str
    path: str
    mode: str | None
    technique: str
    laser_range_m: float | None
    ground_truth: str
    evaluation: TrajectoryEvaluation
    ground_truth_traj: Trajectory  # the ground truth within the estimate's time span
    odometry_aligned: F64 | None = None  # (N, 3) odometry moved onto the truth at its first pose
    n_tags: I64 | None = None  # per estimate (all of them), when the run has trajectory.csv
    map_path: str | None = None
    tags_path: str | None = None
    warnings: list[str] = field(default_factory=list)
    laser_max_reading_m: float | None = None  # the longest valid reading the run's scans gave

    @property
    def metrics(self) -> TrajectoryMetrics:
        return self.evaluation.metrics

    def laser_range_label(self) -> str:
        return laser_range_label(self.laser_range_m, self.laser_max_reading_m)

    def comparison_row(self) -> dict[str, Any]:
        m = self.metrics
        return {
            "run": self.name,
            "technique": self.technique,
            "laser_range": self.laser_range_label(),
            "laser_range_m": self.laser_range_m,
            "position_mean_m": _num(m.position_m.mean),
            "yaw_mean_rad": _num(m.yaw_rad.mean),
            "position_rmse_m": _num(m.position_m.rmse),
            "position_max_m": _num(m.position_m.max),
            "yaw_rmse_rad": _num(m.yaw_rad.rmse),
            "yaw_max_rad": _num(m.yaw_rad.max),
        }

    def to_dict(self) -> dict[str, Any]:
        ev = self.evaluation
        a = ev.association
        t = ev.transform
        return {
            "name": self.name,
            "path": self.path,
            "mode": self.mode,
            "technique": self.technique,
            "laser_range_m": self.laser_range_m,
            "laser_max_reading_m": self.laser_max_reading_m,
            "laser_range": self.laser_range_label(),
            "ground_truth": self.ground_truth,
            "alignment": {
                "mode": ev.align,
                "transform": {"x_m": float(t[0]), "y_m": float(t[1]), "yaw_rad": float(t[2])},
            },
            "association": {
                "n_estimates": a.n_estimates, "n_matched": a.n_matched,
                "n_before_ground_truth": a.n_before, "n_after_ground_truth": a.n_after,
                "n_in_ground_truth_gaps": a.n_in_gaps,
                "max_gap_s": ev.max_gap_s,
            },
            "metrics": self.metrics.to_dict(),
            "map": self.map_path,
            "tags": self.tags_path,
            "warnings": list(self.warnings),
        }


@dataclass
class EvaluationResult:
    runs: list[RunEvaluation]
    settings: dict[str, Any]
    warnings: list[str] = field(default_factory=list)

    def comparison(self) -> list[dict[str, Any]]:
        return [r.comparison_row() for r in self.runs]

    def to_dict(self) -> dict[str, Any]:
        return {
            "settings": dict(self.settings),
            "runs": [r.to_dict() for r in self.runs],
            "comparison": self.comparison(),
            "warnings": list(self.warnings),
        }


def _num(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def technique_label(mode: str | None, tag_update: str | None = None) -> str:
    """run.json ``mode`` (and the fusion's ``tag_update``) to the paper's Table 1 wording."""
    if mode == "amcl":
        return "AMCL"
    if mode == "fused":
        if tag_update in (None, "resample"):
            return "Proposed"
        return f"Fused ({tag_update})"
    return mode or "unknown"


#: Readings reaching this share of range_max count as reaching it (a 5 m laser in a corridor
#: returns 4.99 m at most, not 5).
_RANGE_REACHED = 0.8


def laser_range_label(range_m: float | None, max_reading_m: float | None = None) -> str:
    """"Low (5 m)" / "High (20 m)", by the laser's range_max, or by the longest reading actually
    seen when that stops well short of it (a scanner rated 250 m whose readings end at 20 m
    indoors is labelled "High (20 m seen, 250 m rated)")."""
    if range_m is None or not math.isfinite(range_m):
        return "unknown"
    if max_reading_m is not None and math.isfinite(max_reading_m) and 0 < max_reading_m < _RANGE_REACHED * range_m:
        seen = math.ceil(max_reading_m)
        kind = "Low" if seen <= LOW_RANGE_MAX_M else "High"
        return f"{kind} ({seen:g} m seen, {range_m:g} m rated)"
    kind = "Low" if range_m <= LOW_RANGE_MAX_M else "High"
    return f"{kind} ({range_m:g} m)"


# --------------------------------------------------------------------------- one trajectory


def evaluate_trajectory(
    ground_truth: Trajectory,
    estimate: Trajectory,
    *,
    align: str = "none",
    max_gap_s: float | None = None,
    delta_m: float = 1.0,
    converge_threshold_m: float = 0.3,
    converge_hold_s: float = 2.0,
    lost_threshold_m: float = 1.0,
    segments: Sequence[str] | None = None,
) -> TrajectoryEvaluation:
    """Associate, align and measure one estimate (``segments``: one label per estimate).

    ``max_gap_s`` None: from the ground truth's own rate (:func:`auto_max_gap_s`)."""
    _check_settings(align, max_gap_s, delta_m, converge_threshold_m, converge_hold_s,
                    lost_threshold_m)
    if len(estimate) == 0:
        raise EvaluationError(f"estimate {estimate.source!r} has no poses")
    if max_gap_s is None:
        max_gap_s = auto_max_gap_s(ground_truth)
    assoc = associate(ground_truth, estimate, max_gap_ns=round(max_gap_s * NS_PER_S))
    idx = assoc.est_index
    raw = estimate.poses[idx]
    transform = alignment_transform(align, raw, assoc.gt_poses)
    # "none" keeps the poses bit for bit (no round trip through the identity).
    est_all = estimate.poses if align == "none" else apply_transform(transform, estimate.poses)
    matched = est_all[idx]
    # Travelled distance along the full ground truth, read off at the matched stamps.
    d_gt = travelled_distance(ground_truth.poses[:, :2])
    d = np.interp(
        assoc.stamps_ns.astype(np.float64), ground_truth.stamps_ns.astype(np.float64), d_gt
    )
    segs = [""] * len(idx)
    if segments is not None:
        if len(segments) != len(estimate):
            raise EvaluationError(
                f"{len(segments)} segment labels for {len(estimate)} estimates in "
                f"{estimate.source!r}"
            )
        segs = [segments[k] for k in idx.tolist()]
    metrics = compute_metrics(
        assoc.stamps_ns, matched, assoc.gt_poses, d,
        n_estimates=len(estimate), start_ns=int(estimate.stamps_ns[0]), delta_m=delta_m,
        converge_threshold_m=converge_threshold_m, converge_hold_s=converge_hold_s,
        lost_threshold_m=lost_threshold_m, segments=segs if segments is not None else None,
    )
    return TrajectoryEvaluation(
        association=assoc,
        align=align,
        transform=np.asarray(transform, dtype=np.float64),
        est_aligned=est_all,
        matched_est=matched,
        position_error_m=position_errors(matched, assoc.gt_poses),
        yaw_error_rad=yaw_errors(matched, assoc.gt_poses),
        segments=segs,
        metrics=metrics,
        start_ns=int(estimate.stamps_ns[0]),
        max_gap_s=float(max_gap_s),
    )


def _check_settings(
    align: str, max_gap_s: float | None, delta_m: float, converge_threshold_m: float,
    converge_hold_s: float, lost_threshold_m: float,
) -> None:
    if align not in ALIGN_MODES:
        raise EvaluationError(f"--align {align!r} unknown; expected one of {list(ALIGN_MODES)}")
    checks = [
        ("--max-gap", max_gap_s, True), ("--delta", delta_m, False),
        ("--converge-threshold", converge_threshold_m, False),
        ("--converge-hold", converge_hold_s, True), ("--lost-threshold", lost_threshold_m, False),
    ]
    for name, value, zero_ok in checks:
        if value is None:  # --max-gap: automatic
            continue
        ok = math.isfinite(value) and (value >= 0 if zero_ok else value > 0)
        if not ok:
            want = ">= 0" if zero_ok else "> 0"
            raise EvaluationError(f"{name} {value!r} is not a number {want}")


# --------------------------------------------------------------------------- ground truth


@dataclass(frozen=True)
class GroundTruthSource:
    kind: str  # "run_log" | "log" | "tum" | "trajectory"
    path: str | None = None
    topic: str | None = None
    trajectory: Trajectory | None = None

    def describe(self) -> str:
        if self.kind == "tum":
            return f"TUM file {self.path}"
        if self.kind == "trajectory":
            return f"trajectory {self.trajectory.source if self.trajectory else ''}"
        if self.kind == "log":
            return f"log {self.path} topic {self.topic or '(ground-truth role)'}"
        return "ground-truth role of each run's log"


def parse_ground_truth(spec: str | Path | Trajectory | None) -> GroundTruthSource:
    """``None``, ``"LOG:/topic"``, ``"LOG"`` (a log file or rosbag2 folder) or a TUM file."""
    if spec is None:
        return GroundTruthSource("run_log")
    if isinstance(spec, Trajectory):
        return GroundTruthSource("trajectory", trajectory=spec)
    s = str(spec)
    head, sep, tail = s.rpartition(":")
    if sep and tail.startswith("/") and head and not Path(s).exists():
        if not Path(head).exists():
            raise EvaluationError(f"ground-truth log {head!r} (from {s!r}) does not exist")
        return GroundTruthSource("log", path=head, topic=tail)
    p = Path(s)
    if not p.exists():
        raise EvaluationError(
            f"ground truth {s!r} does not exist; expected a TUM file, LOG or LOG:/topic"
        )
    if p.is_dir() or p.suffix.lower() in _LOG_SUFFIXES:
        return GroundTruthSource("log", path=s, topic=None)
    return GroundTruthSource("tum", path=s)


def read_log_ground_truth(path: str | Path, topic: str | None = None) -> Trajectory:
    """Ground truth from a log through ``tagloc_cli.logs`` (sorted by stamp, duplicates dropped)."""
    # Imported at call time: reading logs pulls in rosbags/mcap, which TUM-only use never needs.
    from tagloc_cli.logs import GroundTruthEvent, open_log

    topics = {"ground_truth": topic} if topic else {}
    stamps: list[int] = []
    mats: list[Any] = []
    with open_log(path, topics=topics) as reader:
        try:
            gt_topic = reader.topic_for("ground_truth")
        except TaglocError as exc:
            raise EvaluationError(
                f"{exc} (for evaluate: pass --ground-truth {path}:/topic or a TUM file)"
            ) from None
        for ev in reader.events(roles={"ground_truth"}):
            if not isinstance(ev, GroundTruthEvent):
                continue
            stamps.append(int(ev.stamp_ns))
            mats.append(np.asarray(ev.pose_se3, dtype=np.float64))
    name = f"{path}:{gt_topic}"
    if not stamps:
        raise EvaluationError(f"ground-truth topic {gt_topic!r} in {str(path)!r} has no messages")
    st, m = sort_by_stamp(stamps, np.stack(mats))
    positions, quats = geometry.se3_to_tq(m)
    poses = geometry.se3_to_se2(m)
    if not np.all(np.isfinite(poses)):
        k = int(np.flatnonzero(~np.all(np.isfinite(poses), axis=1))[0])
        raise EvaluationError(
            f"ground truth {name!r}: pose at stamp {int(st[k])} ns is not finite (NaN/inf)"
        )
    return Trajectory(st, poses, positions=positions, quats=quats, source=name)


# --------------------------------------------------------------------------- run folders


@dataclass
class RunData:
    path: Path
    name: str
    estimate: Trajectory
    table: RunTable | None
    run_json: dict[str, Any] | None
    odometry: Trajectory | None
    warnings: list[str] = field(default_factory=list)


def load_run(path: str | Path) -> RunData:
    """Read a run folder (or a bare TUM estimate file)."""
    p = Path(path)
    if not p.exists():
        raise EvaluationError(f"run folder {str(path)!r} does not exist")
    if p.is_file():
        return RunData(p, p.stem, read_tum(p), None, None, None)
    csv_path = p / "trajectory.csv"
    tum_path = p / "trajectory.tum"
    table: RunTable | None = None
    if csv_path.is_file():
        table = read_run_csv(csv_path)
        estimate = table.trajectory
    elif tum_path.is_file():
        estimate = read_tum(tum_path)
    else:
        raise EvaluationError(
            f"run folder {str(path)!r} has no trajectory.csv or trajectory.tum; "
            "expected a folder written by 'tagloc replay --out'"
        )
    run_json: dict[str, Any] | None = None
    rj = p / "run.json"
    warnings: list[str] = []
    if rj.is_file():
        try:
            loaded = json.loads(rj.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise EvaluationError(f"{str(rj)!r} is not valid JSON: {exc}") from None
        if not isinstance(loaded, dict):
            raise EvaluationError(f"{str(rj)!r}: expected a JSON object")
        run_json = loaded
    odometry: Trajectory | None = None
    odo = p / "odometry.tum"
    if odo.is_file():
        try:
            odometry = read_tum(odo)
        except EvaluationError as exc:
            warnings.append(f"odometry not drawn: {exc}")
    return RunData(p, p.name or str(p), estimate, table, run_json, odometry, warnings)


def _resolve_near(run_dir: Path, value: Any, *candidates: Any) -> Path | None:
    """An existing path: absolute / relative to the working folder / relative to the run folder."""
    for v in (*candidates, value):
        if not v:
            continue
        q = Path(str(v))
        if q.exists():
            return q
        if not q.is_absolute() and (run_dir / q).exists():
            return run_dir / q
    return None


def _run_log_source(run: RunData) -> tuple[str, str | None]:
    rj = run.run_json
    if rj is None:
        raise EvaluationError(
            f"run {str(run.path)!r} has no run.json naming its log; pass --ground-truth "
            "(a TUM file or LOG:/topic)"
        )
    log = rj.get("log") or {}
    if isinstance(log, str):
        log = {"path": log}
    if not isinstance(log, dict) or not log.get("path"):
        raise EvaluationError(
            f"{str(run.path / 'run.json')!r}: no log.path; pass --ground-truth"
        )
    found = _resolve_near(run.path, log.get("path"), log.get("abspath"))
    if found is None:
        raise EvaluationError(
            f"log {log.get('path')!r} named in {str(run.path / 'run.json')!r} does not exist; "
            "pass --ground-truth (a TUM file or LOG:/topic)"
        )
    topics = rj.get("topics") or {}
    topic = topics.get("ground_truth") if isinstance(topics, dict) else None
    return str(found), topic


# --------------------------------------------------------------------------- many runs


def evaluate_runs(
    run_dirs: Sequence[str | Path],
    ground_truth: str | Path | Trajectory | None = None,
    align: str = "none",
    max_gap_s: float | None = None,
    delta_m: float = 1.0,
    converge_threshold_m: float = 0.3,
    converge_hold_s: float = 2.0,
    lost_threshold_m: float = 1.0,
    time_offset_s: float = 0.0,
    progress: ProgressFn | None = None,
) -> EvaluationResult:
    """Evaluate each run against its ground truth. See the module docstring.

    ``time_offset_s`` is added to the ground truth's stamps before matching: a ground truth
    recorded on another clock (motion capture on its own machine) whose stamps run ahead of the
    log's by 0.2 s needs -0.2. ``max_gap_s`` None (the default) takes each ground truth's own
    rate (:func:`~tagloc_cli.evaluation.association.auto_max_gap_s`)."""
    if not run_dirs:
        raise EvaluationError("no run folders given")
    _check_settings(align, max_gap_s, delta_m, converge_threshold_m, converge_hold_s,
                    lost_threshold_m)
    if not math.isfinite(time_offset_s):
        raise EvaluationError(f"--time-offset {time_offset_s!r} is not a finite number of seconds")
    offset_ns = round(time_offset_s * NS_PER_S)
    source = parse_ground_truth(ground_truth)
    cache: dict[tuple[str, str | None], Trajectory] = {}

    def gt_for(run: RunData) -> tuple[Trajectory, str]:
        if source.kind == "trajectory":
            assert source.trajectory is not None
            return source.trajectory, source.describe()
        if source.kind == "tum":
            key: tuple[str, str | None] = ("tum", source.path)
            if key not in cache:
                assert source.path is not None
                cache[key] = read_tum(source.path)
            return cache[key], str(source.path)
        if source.kind == "log":
            path, topic = str(source.path), source.topic
        else:
            if run.run_json is None and run.path.is_file():
                raise EvaluationError(
                    f"estimate {str(run.path)!r} is a bare TUM file; pass --ground-truth"
                )
            path, topic = _run_log_source(run)
        key = (path, topic)
        if key not in cache:
            cache[key] = read_log_ground_truth(path, topic)
        return cache[key], cache[key].source

    runs: list[RunEvaluation] = []
    names: set[str] = set()
    total = len(run_dirs)
    for k, rd in enumerate(run_dirs):
        if progress is not None:
            progress("evaluate", k, total)
        run = load_run(rd)
        gt, gt_desc = gt_for(run)
        if offset_ns:
            gt = replace(gt, stamps_ns=gt.stamps_ns + offset_ns)
            gt_desc = f"{gt_desc} shifted by {time_offset_s:+g} s"
        segments = run.table.segment if run.table is not None else None
        try:
            ev = evaluate_trajectory(
                gt, run.estimate, align=align, max_gap_s=max_gap_s, delta_m=delta_m,
                converge_threshold_m=converge_threshold_m, converge_hold_s=converge_hold_s,
                lost_threshold_m=lost_threshold_m, segments=segments,
            )
        except EvaluationError as exc:
            raise EvaluationError(f"run {str(rd)!r}: {exc}") from None
        name = run.name
        n = 2
        while name in names:
            name = f"{run.name}-{n}"
            n += 1
        names.add(name)
        runs.append(_run_evaluation(run, name, gt, gt_desc, ev))
    if progress is not None:
        progress("evaluate", total, total)
    settings = {
        "ground_truth": source.describe(), "align": align,
        "max_gap_s": "auto" if max_gap_s is None else max_gap_s,
        "delta_m": delta_m, "converge_threshold_m": converge_threshold_m,
        "converge_hold_s": converge_hold_s, "lost_threshold_m": lost_threshold_m,
        "time_offset_s": time_offset_s,
    }
    warnings = [f"{r.name}: {w}" for r in runs for w in r.warnings]
    return EvaluationResult(runs=runs, settings=settings, warnings=warnings)


def _run_evaluation(
    run: RunData, name: str, gt: Trajectory, gt_desc: str, ev: TrajectoryEvaluation,
) -> RunEvaluation:
    max_gap_s = ev.max_gap_s
    rj = run.run_json or {}
    warnings = list(run.warnings)
    a = ev.association
    if a.n_unmatched:
        warnings.append(
            f"{a.n_unmatched} of {a.n_estimates} estimates not matched to ground truth "
            f"({a.n_before} before it, {a.n_after} after it, {a.n_in_gaps} in gaps over "
            f"{max_gap_s:g} s)"
        )
    mode = rj.get("mode") if isinstance(rj.get("mode"), str) else None
    lr = rj.get("laser_range_m")
    laser_range = float(lr) if isinstance(lr, int | float) and math.isfinite(lr) else None
    mr = rj.get("laser_max_reading_m")
    max_reading = float(mr) if isinstance(mr, int | float) and math.isfinite(mr) else None
    # The ground truth drawn in the figures: the part the estimate spans.
    t0, t1 = int(run.estimate.stamps_ns[0]), int(run.estimate.stamps_ns[-1])
    lo = max(int(np.searchsorted(gt.stamps_ns, t0, side="left")) - 1, 0)
    hi = int(np.searchsorted(gt.stamps_ns, t1, side="right")) + 1
    gt_part = Trajectory(gt.stamps_ns[lo:hi], gt.poses[lo:hi], source=gt.source)
    odo_aligned = None
    if run.odometry is not None and len(run.odometry):
        odo = run.odometry
        idx, at = interpolate_poses(gt, odo.stamps_ns[:1], max_gap_ns=round(max_gap_s * NS_PER_S))
        anchor = at[0] if idx.size else ev.est_aligned[0]
        t = geometry.se2_ominus(anchor, odo.poses[0])
        odo_aligned = apply_transform(t, odo.poses)
    map_path = tags_path = None
    if rj.get("map"):
        found = _resolve_near(run.path, rj.get("map"))
        if found is None:
            warnings.append(f"map {rj.get('map')!r} from run.json not found; drawn without it")
        else:
            map_path = str(found)
    if rj.get("tags"):
        found = _resolve_near(run.path, rj.get("tags"))
        if found is None:
            warnings.append(f"tag map {rj.get('tags')!r} from run.json not found")
        else:
            tags_path = str(found)
    return RunEvaluation(
        name=name,
        path=str(run.path),
        mode=mode,
        technique=technique_label(mode, (rj.get("fusion") or {}).get("tag_update")),
        laser_range_m=laser_range,
        laser_max_reading_m=max_reading,
        ground_truth=gt_desc,
        evaluation=ev,
        ground_truth_traj=gt_part,
        odometry_aligned=odo_aligned,
        n_tags=run.table.n_tags if run.table is not None else None,
        map_path=map_path,
        tags_path=tags_path,
        warnings=warnings,
    )


__all__ = [
    "EvaluationResult", "GroundTruthSource", "RunEvaluation",
    "TrajectoryEvaluation", "evaluate_runs", "evaluate_trajectory", "load_run",
    "parse_ground_truth", "read_log_ground_truth",
]
