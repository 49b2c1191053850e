"""Agreement with the onboard localizer: a run compared with what the robot believed while
driving (``tagloc evaluate --reference log``).

The reference is another localizer's output recorded in the run's log
(:mod:`tagloc_cli.logs.localizer`: a TF map -> odom composed with the log's odom -> base, or a
pose topic such as ``/amcl_pose``). The run's estimates are matched to it exactly as to a ground
truth (:func:`~tagloc_cli.evaluation.association.associate`: interpolation, the automatic gap from
the reference's own rate), in the map frame, aligned as the ground truth is (``--align``; none
by default) or as ``--reference-align`` says: an onboard localizer whose map frame is not the
run's map's (a reflector layout's, a SLAM session's) needs ``se2``.

This is **agreement, not accuracy**: the onboard localizer has its own errors, and a run that
matches it to a centimetre may share them. It is reported under its own name
(``onboard_agreement`` in metrics.json, ``onboard_agreement.csv``, its own report section),
beside the accuracy against ground truth when the log has both.
"""

from __future__ import annotations

import html
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli.errors import EvaluationError, TaglocError
from tagloc_cli.evaluation.results import TrajectoryEvaluation
from tagloc_cli.evaluation.run_folder import RunData
from tagloc_cli.trajectory.types import Trajectory

#: Shares of time the run stays within these distances (m) of the onboard localizer.
WITHIN_M = (0.1, 0.3, 1.0)
#: A median difference above this (m) without alignment suggests the onboard localizer's map
#: frame is another than the run's map's (a real robot's reflector layout sat 14.5 m away).
FRAME_HINT_M = 2.0
#: The one value ``--reference`` takes today.
REFERENCE_KINDS = ("log",)

TITLE = "Agreement with the onboard localizer (not accuracy)"


@dataclass
class OnboardAgreement:
    """One run against its log's onboard localizer."""

    reference: dict[str, Any]  # the LocalizerOutput as a dict (topic, type, frame, rate, span)
    source: str  # where the reference poses came from, in words
    chosen: str  # why this reference: the best of the candidates, or --reference-topic
    candidates: list[str]
    evaluation: TrajectoryEvaluation
    within: dict[str, float]  # share of matched time within each of WITHIN_M
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        ev = self.evaluation
        a = ev.association
        m = ev.metrics
        return {
            "meaning": "agreement with the onboard localizer recorded in the log, not accuracy",
            "reference": dict(self.reference),
            "reference_source": self.source,
            "chosen": self.chosen,
            "candidates": list(self.candidates),
            "association": {
                "n_estimates": a.n_estimates, "n_matched": a.n_matched,
                "n_before_reference": a.n_before, "n_after_reference": a.n_after,
                "n_in_reference_gaps": a.n_in_gaps, "max_gap_s": ev.max_gap_s,
            },
            "position_difference_m": m.position_m.to_dict(),
            "yaw_difference_rad": m.yaw_rad.to_dict(),
            "time_within_m": dict(self.within),
            "alignment": {"mode": ev.align, "transform": {
                "x_m": float(ev.transform[0]), "y_m": float(ev.transform[1]),
                "yaw_rad": float(ev.transform[2])}},
            "warnings": list(self.warnings),
        }


def check_reference(reference: str | None, reference_topic: str | None) -> str | None:
    """The reference kind asked for (``--reference-topic`` alone implies ``log``), or None."""
    if reference is None:
        return "log" if reference_topic is not None else None
    if reference not in REFERENCE_KINDS:
        raise EvaluationError(f"--reference {reference!r} unknown; expected one of "
                              f"{list(REFERENCE_KINDS)} (the onboard localizer in the run's log)")
    return reference


class OnboardReferences:
    """The onboard references of the logs a set of runs names, each log read once."""

    def __init__(self, topic: str | None = None, base_frame: str | None = None,
                 map_frame: str = "map", odom_frame: str = "odom") -> None:
        self.topic = topic
        self.base_frame = base_frame
        self.map_frame = map_frame
        self.odom_frame = odom_frame
        self._cache: dict[tuple[str, str | None], tuple[Any, str, list[str]]] = {}

    def _reference(self, log: str, base_frame: str | None) -> tuple[Any, str, list[str]]:
        key = (log, base_frame)
        if key not in self._cache:
            from tagloc_cli.logs import open_log
            from tagloc_cli.logs.localizer import choose_reference, find_localizers, read_reference

            with open_log(log) as reader:
                cands = find_localizers(reader, map_frame=self.map_frame, odom_frame=self.odom_frame)
                _refuse_ground_truth(reader, self.topic, cands, log)
                pick = choose_reference(cands, self.topic, log, map_frame=self.map_frame,
                                        odom_frame=self.odom_frame,
                                        topics={t: i.msgtype for t, i in reader.topics.items()})
                ref = read_reference(reader, pick, base_frame=base_frame)
            listed = [c.describe() for c in cands]
            chosen = (f"--reference-topic {self.topic}" if self.topic is not None else
                      f"the best of {len(cands)} candidate(s) (TF map -> odom first, then "
                      "amcl_pose, then by type and message count)")
            self._cache[key] = (ref, chosen, listed)
        return self._cache[key]

    def agreement(self, run: RunData, log: str, *, align: str = "none", delta_m: float = 1.0,
                  rpe_pairs: str = "consecutive") -> OnboardAgreement:
        """``run`` against the onboard localizer of ``log`` (see the module docstring), aligned
        as the ground truth is (``align``: a localizer whose map frame is not the run's map's
        needs ``se2``; see :data:`FRAME_HINT_M`). The base frame a map -> odom reference is
        composed with: ``--base-frame``, else the one the run's odometry came from
        (:func:`run_base_frame`), else the log's only one."""
        from tagloc_cli.evaluation.api import evaluate_trajectory

        base = self.base_frame if self.base_frame is not None else run_base_frame(run)
        try:
            ref, chosen, listed = self._reference(log, base)
        except TaglocError as exc:
            raise EvaluationError(str(exc)) from None
        traj: Trajectory = ref.at(run.estimate.stamps_ns)
        where = f"onboard localizer {ref.output.describe()} of {log!r}"
        if len(traj) == 0:
            raise EvaluationError(f"run {str(run.path)!r}: the {where} gives no pose at any of the "
                                  f"run's {len(run.estimate)} stamps (no overlap in time)")
        try:
            ev = evaluate_trajectory(traj, run.estimate, align=align, max_gap_s=None,
                                     delta_m=delta_m, rpe_pairs=rpe_pairs)
        except EvaluationError as exc:
            raise EvaluationError(f"run {str(run.path)!r} against the {where}: {exc}") from None
        from tagloc_cli.evaluation.metrics import hold_weights, time_fraction

        w = hold_weights(ev.stamps_ns)
        within = {f"{d:g}": time_fraction(ev.position_error_m <= d, w) for d in WITHIN_M}
        warnings = []
        med = ev.metrics.position_m.median
        if align == "none" and np.isfinite(med) and med > FRAME_HINT_M:
            warnings.append(
                f"the run and the onboard localizer differ by {med:.3g} m (median): its map frame "
                "is likely not the run's map's; --reference-align se2 compares them after a rigid "
                "fit")
        return OnboardAgreement(ref.output.to_dict(), ref.source, chosen, listed, ev, within,
                                warnings)


def _refuse_ground_truth(reader: Any, topic: str | None, cands: list[Any], log: str) -> None:
    """``--reference-topic`` naming the log's ground truth: the candidates leave it out on
    purpose (agreement with it would be accuracy under another name); say that, rather than
    that it is no pose topic in the map frame."""
    from tagloc_cli.logs.roles import is_ground_truth_name

    if topic is None or topic not in reader.topics or any(c.topic == topic for c in cands):
        return
    if topic == reader.roles.get("ground_truth"):
        what = "the log's ground-truth topic"
    elif is_ground_truth_name(topic):
        what = "named as ground truth"
    else:
        return
    raise EvaluationError(
        f"--reference-topic {topic!r} in {log!r} is {what}, never an onboard localizer: evaluate "
        f"measures accuracy against it (its default, or --ground-truth {log}:{topic}); "
        f"candidates for --reference: {[c.topic for c in cands] or 'none'}")


def run_base_frame(run: RunData) -> str | None:
    """The base frame the run's replay took its odometry from TF with (run.json
    ``topics.odom_from_tf``, read as map agreement reads it), or None (odometry from a topic, or
    not recorded): the same robot base the onboard localizer's map -> odom is composed with, so
    ``--base-frame`` need not be given twice."""
    from tagloc_cli.evaluation.scan_source import tf_odometry_base

    topics = (run.run_json or {}).get("topics")
    return tf_odometry_base(topics.get("odom_from_tf") if isinstance(topics, dict) else None)


# --------------------------------------------------------------------------- report pieces


def _cell(v: float | None, digits: int = 3) -> str:
    if v is None or not np.isfinite(v):
        return "-"
    return f"{v:.{digits}f}"


def summary_rows(runs: list[Any]) -> tuple[list[str], list[list[str]]]:
    """The report's table: one row per run that has an onboard agreement."""
    header = ["run", "reference", "matched", "pos. diff. mean (m)", "pos. diff. max (m)",
              "yaw diff. mean (rad)"] + [f"within {d:g} m (%)" for d in WITHIN_M]
    rows = []
    for r in runs:
        ob: OnboardAgreement | None = getattr(r, "onboard", None)
        if ob is None:
            continue
        m = ob.evaluation.metrics
        rows.append([
            r.name, ob.reference.get("description", ""), f"{m.n_matched} of {m.n_estimates}",
            _cell(m.position_m.mean), _cell(m.position_m.max), _cell(m.yaw_rad.mean),
            *(_cell(100.0 * ob.within[f"{d:g}"], 1) for d in WITHIN_M),
        ])
    return header, rows


def report_markdown(runs: list[Any]) -> list[str]:
    # report imports this module at its top: its table writers are imported here, when called
    from tagloc_cli.evaluation.report import _md_table

    header, rows = summary_rows(runs)
    if not rows:
        return []
    lines = [f"## {TITLE}", "",
             "Each run against the localizer the robot ran while the log was recorded, in the "
             "map frame: how far the offline run is from what the robot believed. Both have "
             "errors; this is not accuracy.", ""]
    lines += _md_table(header, rows)
    lines.append("")
    for r in runs:
        if getattr(r, "onboard", None) is not None:
            ob = r.onboard
            lines.append(f"- {r.name}: reference {ob.source}; chosen as {ob.chosen}; alignment "
                         f"{ob.evaluation.align}")
    lines.append("")
    return lines


def report_html(runs: list[Any]) -> str:
    from tagloc_cli.evaluation.report import _html_table

    header, rows = summary_rows(runs)
    if not rows:
        return ""
    notes = "".join(f"<li>{html.escape(r.name)}: reference {html.escape(r.onboard.source)}; "
                    f"chosen as {html.escape(r.onboard.chosen)}; alignment "
                    f"{html.escape(r.onboard.evaluation.align)}</li>"
                    for r in runs if getattr(r, "onboard", None) is not None)
    return (f"<h2>{html.escape(TITLE)}</h2><p>Each run against the localizer the robot ran while "
            "the log was recorded, in the map frame. Both have errors; this is not accuracy.</p>"
            f"{_html_table(header, rows)}<ul>{notes}</ul>")


def agreement_csv(runs: list[Any]) -> str | None:
    """``onboard_agreement.csv``: one row per matched estimate; None when no run has one."""
    from tagloc_cli.evaluation.report import _csv_field

    lines = ["run,stamp_ns,time_s,position_difference_m,yaw_difference_rad"]
    any_run = False
    for r in runs:
        ob: OnboardAgreement | None = getattr(r, "onboard", None)
        if ob is None:
            continue
        any_run = True
        ev = ob.evaluation
        rel = (ev.stamps_ns - ev.start_ns).astype(np.float64) / 1e9
        name = _csv_field(r.name)
        for s, t, pe, ye in zip(ev.stamps_ns.tolist(), rel.tolist(), ev.position_error_m.tolist(),
                                ev.yaw_error_rad.tolist(), strict=True):
            lines.append(f"{name},{s},{t:.9f},{pe:.9f},{ye:.9f}")
    return "\n".join(lines) + "\n" if any_run else None


def figure(run: Any) -> bytes | None:
    """``onboard_<run>.png``: the difference from the onboard localizer against time, with the
    error against ground truth on the same axes when the run has one (None without a reference)."""
    ob: OnboardAgreement | None = getattr(run, "onboard", None)
    if ob is None:
        return None
    from tagloc_cli.evaluation.figures import figure_module, png_bytes

    fig = figure_module()(figsize=(9, 5), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ev = ob.evaluation
    t = (ev.stamps_ns - ev.start_ns).astype(np.float64) / 1e9
    ax1.plot(t, ev.position_error_m, lw=0.9, color="tab:purple", label="onboard localizer difference")
    ax2.plot(t, ev.yaw_error_rad, lw=0.9, color="tab:purple")
    gt = getattr(run, "evaluation", None)
    if gt is not None:
        tg = (gt.stamps_ns - gt.start_ns).astype(np.float64) / 1e9
        ax1.plot(tg, gt.position_error_m, lw=0.9, color="tab:blue", label="error against ground truth")
        ax2.plot(tg, gt.yaw_error_rad, lw=0.9, color="tab:blue")
    ax1.set_ylabel("position (m)")
    ax2.set_ylabel("|yaw| (rad)")
    ax2.set_xlabel("time since first estimate (s)")
    ax1.set_title(f"{run.name}: against the onboard localizer (agreement, not accuracy)")
    for ax in (ax1, ax2):
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    ax1.legend(loc="upper right", fontsize=8)
    return png_bytes(fig)


def write_files(runs: list[Any], folder: Path) -> dict[str, str]:
    """The onboard files of a report folder; their names for metrics.json's ``files``."""
    text = agreement_csv(runs)
    if text is None:
        return {}
    (folder / "onboard_agreement.csv").write_text(text, encoding="utf-8")
    return {"onboard_agreement_csv": "onboard_agreement.csv"}
