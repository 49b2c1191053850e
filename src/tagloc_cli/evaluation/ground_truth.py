"""Where a run's ground truth comes from (:func:`parse_ground_truth`: a log's topic, a TUM file, a
:class:`~tagloc_cli.trajectory.Trajectory`, or the log a run's run.json names,
:func:`run_log_source`) and reading it from a log (:func:`read_log_ground_truth`)."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli import geometry
from tagloc_cli.errors import EvaluationError, TaglocError
from tagloc_cli.evaluation.run_folder import RunData, resolve_near
from tagloc_cli.log_files import LOG_SUFFIXES, log_size_bytes
from tagloc_cli.trajectory.interpolation import sort_by_stamp
from tagloc_cli.trajectory.types import Trajectory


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
    if p.is_dir() or p.suffix.lower() in LOG_SUFFIXES:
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


def run_log_path(run: RunData, override: str | Path | None = None, purpose: str | None = None) -> str:
    """The run's log: ``override`` (``--log``, for a log that has moved), else the one its
    run.json names (found as :func:`resolve_near` finds it). ``purpose``: what reads the log
    other than the ground truth (map agreement's scans): then only --log can stand in for it,
    and the error says so."""
    if override is not None:
        if not Path(override).exists():
            raise EvaluationError(f"--log {str(override)!r} does not exist")
        return str(override)
    instead = ("pass --ground-truth (a TUM file or LOG:/topic) or --log" if purpose is None else
               f"{purpose} reads it: pass --log LOG")
    rj = run.run_json
    if rj is None:
        raise EvaluationError(f"run {str(run.path)!r} has no run.json naming its log; {instead}")
    log = rj.get("log") or {}
    if isinstance(log, str):
        log = {"path": log}
    if not isinstance(log, dict) or not log.get("path"):
        raise EvaluationError(f"{str(run.path / 'run.json')!r}: no log.path; {instead}")
    found = resolve_near(run.path, log.get("path"), log.get("abspath"))
    if found is None:
        raise EvaluationError(
            f"log {log.get('path')!r} named in {str(run.path / 'run.json')!r} does not exist (it "
            f"was at {log.get('abspath') or log.get('path')!r} when the run was replayed); pass "
            "--log to say where it is now"
            + (", or --ground-truth (a TUM file or LOG:/topic)" if purpose is None else "")
        )
    return str(found)


def run_log_source(run: RunData, override: str | Path | None = None) -> tuple[str, str | None]:
    """The run's log (:func:`run_log_path`) and its ground-truth topic from run.json."""
    path = run_log_path(run, override)
    rj = run.run_json or {}
    topics = rj.get("topics") or {}
    topic = topics.get("ground_truth") if isinstance(topics, dict) else None
    return path, topic


def log_has_ground_truth(path: str | Path, topic: str | None) -> bool:
    """Whether the log has a ground-truth topic (the one named, or one the role detection finds)."""
    from tagloc_cli.logs import open_log

    if topic:
        return True  # named: reading it says what is wrong if it is not there
    with open_log(path) as reader:
        return "ground_truth" in reader.roles


def log_mismatch(run: RunData, used: str | Path, how: str,
                 sizes: dict[Path, int] | None = None) -> str | None:
    """A warning when ``used`` (the log given as ``how``: ``--log``, ``--ground-truth``, or the
    path run.json names) differs in size from the log the run was replayed from (run.json's
    ``log.size_bytes``); None when it matches or run.json records no size.

    A warning, not an error: a log re-compressed, re-indexed or converted (ROS1 -> rosbag2) holds
    the same recording in other bytes, and the user may know that. Different sizes under another
    name is how evaluating against another recording looks (a 16 m "error" otherwise silent).
    ``sizes``: the sizes measured so far, per resolved path (several runs of one log: one walk)."""
    log = (run.run_json or {}).get("log")
    if not isinstance(log, dict):
        return None
    want = log.get("size_bytes")
    if not isinstance(want, int) or isinstance(want, bool) or want <= 0:
        return None
    try:
        if sizes is None:
            got = log_size_bytes(used)
        else:
            key = Path(used).resolve()
            if key not in sizes:
                sizes[key] = log_size_bytes(used)
            got = sizes[key]
    except OSError:
        return None  # reading it says what is wrong
    if got == want:
        return None
    named = log.get("abspath") or log.get("path")
    return (f"{how} {str(used)!r} ({got} bytes) is not the log this run was replayed from, "
            f"{named!r} ({want} bytes, run.json): the results compare the run with another "
            "recording unless it is the same one re-compressed or converted")


def other_logs(run: RunData, source: GroundTruthSource, log_path: str | Path | None,
               reads_log: bool, sizes: dict[Path, int] | None = None) -> list[str]:
    """Warnings for the logs this evaluation reads for ``run`` that are not the one it was
    replayed from (:func:`log_mismatch`), each log once.
    ``reads_log``: map agreement or an onboard reference reads the run's log. ``sizes``: the
    logs' sizes measured so far (:func:`log_mismatch`), kept across runs by the caller."""
    if run.run_json is None:
        return []
    used: list[tuple[str, str]] = []
    if source.kind == "log" and source.path is not None:
        used.append((source.path, "--ground-truth log"))
    if log_path is not None:
        used.append((str(log_path), "--log"))
    elif source.kind == "run_log" or reads_log:
        with contextlib.suppress(EvaluationError):  # said where the log is read
            used.append((run_log_path(run), "log"))
    out: list[str] = []
    seen: set[Path] = set()
    for path, how in used:
        key = Path(path).resolve()
        if key in seen:
            continue
        seen.add(key)
        w = log_mismatch(run, path, how, sizes)
        if w is not None:
            out.append(w)
    return out
