"""The batch manifest: which logs, which parameter sets, which seeds.

```yaml
logs:                                 # each entry: one log, or a glob of logs sharing a map
  - log: sample_logs/corridor_*.bag
    map: maps/corridor.yaml
    tags: maps/corridor_tags.yaml     # optional; needed by sets in mode fused
    ground_truth: log                 # log (default: the log's ground-truth role), /topic (that
                                      # topic of this log), LOG:/topic, or a TUM file
    initial_pose: gt                  # gt (default) | global | [x, y, yaw]
    initial_cov: [0.25, 0.25, 0.0685] # optional diagonal
    topics: {scan: /scan}             # optional role -> topic
    base_frame: base_footprint        # optional: the robot's base frame in TF (replay --base-frame)
    name: corridor                    # optional label in case names (default: the file stem)
    reference_error_m: 0.12           # optional: a reference's error on it (tune's summary)
defaults: {max_particles: 3000}       # applied to every set (the set's own values win)
params:                               # named parameter sets
  amcl: {mode: amcl}
  fused: {mode: fused}
  tuned: {mode: fused, params: tuned.yaml, alpha1: 0.1}   # file(s), then inline overrides
  global: {mode: amcl, initial: global}                   # a set may override the start
seeds: [0, 1, 2]                      # or 3, meaning 0, 1, 2
evaluate: {align: none}               # optional: evaluate settings (align, max_gap_s, ...)
```

Paths are relative to the manifest's folder. A set's parameters: ``defaults`` (file, then
inline) < the set's file(s) < the set's inline values (``overrides:`` or plain keys). Inline
keys are nav2 AMCL names or tagloc ``tag_*`` fusion names.

:func:`load_manifest` checks everything it can before anything runs (paths, maps, tag maps,
parameter names and values, modes) and raises one :class:`BatchError` listing every problem.
"""

from __future__ import annotations

import dataclasses
import difflib
import glob
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tagloc_cli.errors import BatchError, TaglocError
from tagloc_cli.io_utils import check_input_file, read_yaml
from tagloc_cli.log_files import LOG_SUFFIXES

TOP_KEYS = ("logs", "params", "defaults", "seeds", "evaluate")
#: The largest seed count ``seeds: N`` may give (N replays of every log x parameter set).
MAX_SEED_COUNT = 100_000
LOG_KEYS = ("log", "map", "tags", "ground_truth", "initial_pose", "initial", "initial_cov",
            "topics", "name", "reference_error_m", "base_frame")
SET_KEYS = ("mode", "params", "overrides", "initial")
EVALUATE_KEYS = {"align": str, "max_gap_s": float, "delta_m": float, "rpe_pairs": str,
                 "converge_threshold_m": float, "converge_hold_s": float,
                 "lost_threshold_m": float}
MODES = ("amcl", "fused")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


@dataclass(frozen=True)
class InitialSpec:
    """How the filter starts (``replay.InitialPose`` in a picklable, JSON-able form)."""

    kind: str = "gt"  # "gt" | "global" | "pose"
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    cov_diag: tuple[float, float, float] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "pose": list(self.pose),
                "cov_diag": list(self.cov_diag) if self.cov_diag is not None else None}


@dataclass(frozen=True)
class LogEntry:
    index: int  # position of its entry in ``logs:`` (several logs may share one entry)
    log: Path  # absolute
    label: str  # used in case names; unique within the manifest
    map_path: Path
    tags_path: Path | None
    ground_truth: str | None  # what evaluate_runs takes; None = the log's ground-truth role
    ground_truth_file: Path | None  # the TUM file, when that is the source (for the case key)
    initial: InitialSpec
    topics: dict[str, str]
    given: str  # the log as written in the manifest (glob or path)
    reference_error_m: float | None = None  # a reference's error on this log (e.g. nav2's)
    base_frame: str | None = None  # the robot's base frame (replay --base-frame); None: odometry's
    # the tag map's frame_id warning (tagmap.frame_id_warning), found where the map is checked:
    # a fused case's replay says it in its warnings, batch and tune once on the console
    tags_note: str | None = None


@dataclass(frozen=True)
class ParamSet:
    name: str
    mode: str
    mapping: dict[str, Any]  # merged names -> values, before defaults are filled in
    filter_params: dict[str, Any]  # every AMCL parameter (AmclParams.to_dict())
    fusion_params: dict[str, Any]  # every fusion parameter in mode fused, else {}
    initial: InitialSpec | None
    files: tuple[str, ...]


@dataclass
class Manifest:
    path: Path
    logs: list[LogEntry]
    sets: dict[str, ParamSet]
    seeds: list[int]
    evaluate: dict[str, Any] = field(default_factory=dict)
    raw_sets: dict[str, dict[str, Any]] = field(default_factory=dict)  # merged, for tune
    seeds_given: bool = False  # the file wrote seeds: (tune's --seeds default defers to it)


def _closest(name: str, valid: Any) -> str:
    close = difflib.get_close_matches(str(name), [str(v) for v in valid], n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def resolve_params(mapping: dict[str, Any], mode: str, source: str) -> tuple[dict[str, Any],
                                                                              dict[str, Any]]:
    """(every AMCL parameter, every fusion parameter or {} in amcl mode) from a merged mapping.

    Unknown names raise :class:`ParamError` naming the closest valid name; bad values raise it
    naming the parameter.
    """
    from tagloc_cli.errors import ParamError
    from tagloc_cli.fusion import FusionParams
    from tagloc_cli.mcl import AmclParams
    from tagloc_cli.mcl.params import REPLAY_NAV2_KEYS
    from tagloc_cli.params import split_overrides

    try:
        filt, fus = split_overrides(dict(mapping))
        fp = AmclParams.from_mapping(filt, source=source).to_dict()
        # (only when given: the digests of the sets not naming them stay as they were)
        fp.update({k: filt[k] for k in REPLAY_NAV2_KEYS if k in filt})
        tp = dataclasses.asdict(FusionParams.from_mapping(fus)) if mode == "fused" else {}
    except ParamError as exc:
        msg = str(exc)
        raise ParamError(msg if msg.startswith(source) else f"{source}: {msg}") from None
    return fp, tp


def parse_initial(value: Any, cov: Any, where: str) -> InitialSpec:
    cov_diag: tuple[float, float, float] | None = None
    if cov is not None:
        vals = _floats(cov, 3)
        if vals is None or any(v < 0 for v in vals):
            raise BatchError(f"{where}.initial_cov: expected [var_x, var_y, var_yaw] (>= 0), got "
                             f"{cov!r}")
        cov_diag = (vals[0], vals[1], vals[2])
    if value is None or value == "gt":
        return InitialSpec("gt", cov_diag=cov_diag)
    if value == "global":
        if cov_diag is not None:  # (what InitialPose.check refuses at each case: said at once)
            raise BatchError(f"{where}: initial_pose global takes no initial_cov (a global start is "
                             f"uniform over the map's free space), got {cov!r}")
        return InitialSpec("global", cov_diag=cov_diag)
    vals = _floats(value.split(",") if isinstance(value, str) else value, 3)
    if vals is None:
        raise BatchError(f"{where}.initial_pose: expected gt, global or [x, y, yaw], got {value!r}")
    return InitialSpec("pose", (vals[0], vals[1], vals[2]), cov_diag)


def _floats(value: Any, n: int) -> list[float] | None:
    if isinstance(value, str | bytes) or not hasattr(value, "__iter__"):
        return None
    try:
        vals = [float(v) for v in value]
    except (TypeError, ValueError):
        return None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        return None
    return vals


def _label(path: Path) -> str:
    name = path.name
    for suf in LOG_SUFFIXES:
        if name.lower().endswith(suf):
            name = name[: -len(suf)]
            break
    return re.sub(r"[^A-Za-z0-9_.+-]", "_", name) or "log"


class _Problems:
    def __init__(self, source: str) -> None:
        self.source = source
        self.items: list[str] = []

    def add(self, text: str) -> None:
        self.items.append(text)

    def raise_if_any(self) -> None:
        if self.items:
            n = len(self.items)
            raise BatchError(f"manifest {self.source!r}: {n} problem{'s' if n > 1 else ''}: "
                             + "; ".join(self.items))


def _rel(base: Path, value: Any) -> Path:
    p = Path(str(value)).expanduser()
    return p if p.is_absolute() else base / p


def _expand_log(base: Path, given: str) -> list[Path]:
    if glob.has_magic(given):
        pattern = str(_rel(base, given))
        return [Path(p) for p in sorted(glob.glob(pattern))]
    p = _rel(base, given)
    return [p] if p.exists() else []


def _ground_truth(base: Path, log: Path, value: Any, where: str,
                  problems: _Problems) -> tuple[str | None, Path | None]:
    if value is None or value == "log":
        return None, None
    text = str(value)
    if text.startswith("/"):
        if Path(text).exists():  # an absolute TUM path, not a topic
            return text, Path(text)
        return f"{log}:{text}", None
    head, sep, tail = text.rpartition(":")
    if sep and head and tail.startswith("/"):
        gt_log = _rel(base, head)
        if not gt_log.exists():
            problems.add(f"{where}.ground_truth: log {head!r} does not exist ({gt_log})")
        return f"{gt_log.resolve()}:{tail}", None
    p = _rel(base, text)
    if not p.is_file():
        problems.add(f"{where}.ground_truth: {text!r} is not 'log', '/topic', 'LOG:/topic' or an "
                     f"existing TUM file ({p})")
        return None, None
    return str(p.resolve()), p.resolve()


def _param_files(base: Path, value: Any, where: str, problems: _Problems) -> list[Path]:
    if value is None:
        return []
    items = value if isinstance(value, list) else [value]
    out = []
    for item in items:
        if not isinstance(item, str):
            problems.add(f"{where}.params: expected a parameters file (or a list of them), got "
                         f"{item!r}")
            continue
        p = _rel(base, item)
        if not p.is_file():
            problems.add(f"{where}.params: parameters file {item!r} does not exist ({p})")
            continue
        out.append(p)
    return out


def _set_parts(base: Path, spec: Any, where: str,
               problems: _Problems) -> tuple[str | None, list[Path], dict[str, Any], Any]:
    """(mode, files, inline mapping, initial) of a set or of ``defaults``."""
    if spec is None:
        return None, [], {}, None
    if not isinstance(spec, dict):
        problems.add(f"{where}: expected a mapping (mode, params, overrides or parameter names), "
                     f"got {spec!r}")
        return None, [], {}, None
    mode = spec.get("mode")
    if mode is not None and mode not in MODES:
        problems.add(f"{where}.mode: expected one of {list(MODES)}, got {mode!r}")
        mode = None
    files = _param_files(base, spec.get("params"), where, problems)
    inline: dict[str, Any] = {}
    ov = spec.get("overrides")
    if ov is not None:
        if isinstance(ov, dict):
            inline.update({str(k): v for k, v in ov.items()})
        else:
            problems.add(f"{where}.overrides: expected a mapping of parameter names, got {ov!r}")
    for k, v in spec.items():
        if k not in SET_KEYS:
            inline[str(k)] = v
    return mode, files, inline, spec.get("initial")


def load_manifest(path: Path | str) -> Manifest:
    """Read and check a manifest; every problem found is listed in one :class:`BatchError`."""
    from tagloc_cli.params import load_params_file

    path = Path(path)
    check_input_file(path, "manifest", BatchError)
    doc = read_yaml(path, "manifest", BatchError)
    if not isinstance(doc, dict):
        raise BatchError(f"manifest {str(path)!r}: expected a mapping with logs, params and seeds")
    base = path.parent
    problems = _Problems(str(path))
    for k in doc:
        if k not in TOP_KEYS:
            problems.add(f"unknown key {k!r}{_closest(k, TOP_KEYS)}")

    # ---- seeds
    seeds_raw = doc.get("seeds", [0])
    seeds: list[int] = []
    if isinstance(seeds_raw, int) and not isinstance(seeds_raw, bool):
        if seeds_raw < 1:
            problems.add(f"seeds: {seeds_raw!r}; expected a count >= 1 or a list of seeds")
        elif seeds_raw > MAX_SEED_COUNT:  # the list itself would fill the memory (1e11: exit 1)
            problems.add(f"seeds: {seeds_raw!r}; expected a count of at most {MAX_SEED_COUNT}")
        seeds = list(range(min(max(seeds_raw, 0), MAX_SEED_COUNT)))
    elif isinstance(seeds_raw, list) and seeds_raw and all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds_raw):
        seeds = list(dict.fromkeys(seeds_raw))
    else:
        problems.add(f"seeds: {seeds_raw!r}; expected a count >= 1 or a list of integers >= 0")

    # ---- evaluate
    evaluate: dict[str, Any] = {}
    ev_raw = doc.get("evaluate") or {}
    if not isinstance(ev_raw, dict):
        problems.add(f"evaluate: expected a mapping, got {ev_raw!r}")
        ev_raw = {}
    for k, v in ev_raw.items():
        if k not in EVALUATE_KEYS:
            problems.add(f"evaluate: unknown setting {k!r}{_closest(k, EVALUATE_KEYS)}")
        elif EVALUATE_KEYS[k] is float:
            if isinstance(v, bool) or not isinstance(v, int | float):
                problems.add(f"evaluate.{k}: expected a number, got {v!r}")
            else:
                evaluate[k] = float(v)
        else:
            evaluate[k] = str(v)

    # ---- logs
    logs: list[LogEntry] = []
    logs_raw = doc.get("logs")
    if not isinstance(logs_raw, list) or not logs_raw:
        problems.add("logs: expected a non-empty list of {log, map, ...} entries")
        logs_raw = []
    checked_maps: dict[Path, bool] = {}
    checked_tags: dict[Path, str | None] = {}  # each tag map's frame_id warning
    labels: dict[str, int] = {}
    for i, entry in enumerate(logs_raw):
        where = f"logs[{i}]"
        if isinstance(entry, str):
            entry = {"log": entry}
        if not isinstance(entry, dict):
            problems.add(f"{where}: expected a mapping with log and map, got {entry!r}")
            continue
        for k in entry:
            if k not in LOG_KEYS:
                problems.add(f"{where}: unknown key {k!r}{_closest(k, LOG_KEYS)}")
        given = entry.get("log")
        map_given = entry.get("map")
        if not isinstance(given, str) or not given:
            problems.add(f"{where}.log: missing (a log file, rosbag2 folder or glob)")
            continue
        found = _expand_log(base, given)
        if not found:
            what = "matches no log" if glob.has_magic(given) else "does not exist"
            problems.add(f"{where}.log: {given!r} {what} ({_rel(base, given)})")
        map_path: Path | None = None
        if not isinstance(map_given, str) or not map_given:
            problems.add(f"{where}.map: missing (the map_server YAML of the log's map)")
        else:
            map_path = _rel(base, map_given).resolve()
            if map_path not in checked_maps:
                checked_maps[map_path] = _check_map(map_path, f"{where}.map", map_given, problems)
        tags_path: Path | None = None
        if entry.get("tags") is not None:
            tags_path = _rel(base, entry["tags"]).resolve()
            if tags_path not in checked_tags:
                checked_tags[tags_path] = _check_tags(tags_path, f"{where}.tags", entry["tags"],
                                                      problems)
        try:
            init = parse_initial(entry.get("initial_pose", entry.get("initial")),
                                 entry.get("initial_cov"), where)
        except BatchError as exc:
            problems.add(str(exc))
            init = InitialSpec()
        topics_raw = entry.get("topics") or {}
        topics: dict[str, str] = {}
        if not isinstance(topics_raw, dict) or not all(
                isinstance(v, str) and v.startswith("/") for v in topics_raw.values()):
            problems.add(f"{where}.topics: expected a mapping role -> /topic, got {topics_raw!r}")
        else:
            from tagloc_cli.logs import ROLES

            for role, topic in topics_raw.items():
                if role not in ROLES:
                    problems.add(f"{where}.topics: unknown role {role!r}{_closest(role, ROLES)}")
                topics[str(role)] = topic
        ref = entry.get("reference_error_m")
        if ref is not None and (isinstance(ref, bool) or not isinstance(ref, int | float)
                                or not math.isfinite(ref) or ref < 0):
            problems.add(f"{where}.reference_error_m: expected metres >= 0, got {ref!r}")
            ref = None
        base_frame = entry.get("base_frame")
        if base_frame is not None and (not isinstance(base_frame, str) or not base_frame.strip()
                                       or base_frame.startswith("/")):
            problems.add(f"{where}.base_frame: expected a TF frame name such as base_footprint, "
                         f"got {base_frame!r}")
            base_frame = None
        elif base_frame is not None:
            from tagloc_cli.replay.config import DEFAULT_ODOM_FRAME
            from tagloc_cli.replay.frames import base_frame_problem

            # (the map frame and the default odom frame: a set's odom_frame_id is the replay's)
            problem = base_frame_problem(base_frame, DEFAULT_ODOM_FRAME, what=f"{where}.base_frame")
            if problem is not None:
                problems.add(problem)
                base_frame = None
        if map_path is None:
            continue
        for log in found:
            log = log.resolve()
            gt, gt_file = _ground_truth(base, log, entry.get("ground_truth"), where, problems)
            label = str(entry.get("name")) if entry.get("name") and len(found) == 1 else _label(log)
            label = re.sub(r"[^A-Za-z0-9_.+-]", "_", label)
            if label in labels:
                labels[label] += 1
                label = f"{label}-{labels[label]}"
            labels.setdefault(label, 1)
            logs.append(LogEntry(i, log, label, map_path, tags_path, gt, gt_file, init, topics,
                                 given, None if ref is None else float(ref), base_frame,
                                 None if tags_path is None else checked_tags[tags_path]))

    # ---- parameter sets
    sets_raw = doc.get("params")
    if sets_raw is None:
        sets_raw = {"amcl": {"mode": "amcl"}}
    if not isinstance(sets_raw, dict) or not sets_raw:
        problems.add(f"params: expected a mapping of named parameter sets, got {sets_raw!r}")
        sets_raw = {}
    d_mode, d_files, d_inline, d_init = _set_parts(base, doc.get("defaults"), "defaults", problems)
    d_file_map: dict[str, Any] = {}
    for f in d_files:
        try:
            d_file_map.update(load_params_file(f))
        except TaglocError as exc:
            problems.add(f"defaults: {exc}")
    sets: dict[str, ParamSet] = {}
    raw_sets: dict[str, dict[str, Any]] = {}
    for name, spec in sets_raw.items():
        where = f"params.{name}"
        if not _NAME_RE.match(str(name)):
            problems.add(f"{where}: set names may use letters, digits and _ . + - only")
            continue
        mode, files, inline, init_raw = _set_parts(base, spec, where, problems)
        mode = mode or d_mode or "amcl"
        merged: dict[str, Any] = dict(d_file_map)
        merged.update(d_inline)
        for f in files:
            try:
                merged.update(load_params_file(f))
            except TaglocError as exc:
                problems.add(f"{where}: {exc}")
        merged.update(inline)
        init_val = init_raw if init_raw is not None else d_init
        set_init: InitialSpec | None = None
        if init_val is not None:
            try:
                set_init = parse_initial(init_val, None, where)
            except BatchError as exc:
                problems.add(str(exc).replace(".initial_pose", ".initial"))
        try:
            fp, tp = resolve_params(merged, mode, where)
        except TaglocError as exc:
            problems.add(str(exc))
            continue
        if mode == "fused":
            for e in logs:
                if e.tags_path is None:
                    problems.add(f"{where}: mode fused needs a tag map; logs[{e.index}] "
                                 f"({e.given}) has no tags")
                    break
        raw_sets[str(name)] = merged
        sets[str(name)] = ParamSet(str(name), mode, merged, fp, tp, set_init,
                                   tuple(str(f) for f in (*d_files, *files)))
    problems.raise_if_any()
    return Manifest(path=path, logs=logs, sets=sets, seeds=seeds, evaluate=evaluate,
                    raw_sets=raw_sets, seeds_given="seeds" in doc)


def _check_map(path: Path, where: str, given: str, problems: _Problems) -> bool:
    if not path.is_file():
        problems.add(f"{where}: map {given!r} does not exist ({path})")
        return False
    from tagloc_cli.maps import load_map

    try:
        load_map(path)
    except TaglocError as exc:
        problems.add(f"{where}: {exc}")
        return False
    return True


def _check_tags(path: Path, where: str, given: Any, problems: _Problems) -> str | None:
    """Load the tag map (a problem if it cannot be); its frame_id warning line, or None."""
    if not path.is_file():
        problems.add(f"{where}: tag map {given!r} does not exist ({path})")
        return None
    from tagloc_cli.tagmap import frame_id_warning, load_tagmap

    try:
        return frame_id_warning(load_tagmap(path), str(path))
    except TaglocError as exc:
        problems.add(f"{where}: {exc}")
        return None


__all__ = ["InitialSpec", "LogEntry", "Manifest", "ParamSet", "load_manifest", "parse_initial",
           "resolve_params"]
