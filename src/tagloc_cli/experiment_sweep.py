"""``tagloc experiment --sweep NAME=V1,V2,...``: Table 1's techniques against one degradation's size.

Each sweep is one degradation at several values, the others at the shipped logs' own: Table 1's
techniques (AMCL, the paper's method, tagloc's hybrid) x each value x {low, high} x seeds, as
cases on the batch engine (:mod:`tagloc_cli.batch.engines`). Two kinds of degradation:

- replay-time (:data:`tagloc_cli.fusion.degrade.REPLAY_DEGRADATIONS`: tag map, calibration,
  detections): the shipped logs, replayed with the error; AMCL uses no tags, so its cases are run
  once per seed and range and stand beside every value (the ratios' denominators);
- simulate-time (:data:`SIM_SWEEPS`: odometry, laser, camera): the two corridor logs are written
  again per value (the shipped samples' configurations and seed, one setting changed) into
  ``logs/``, then every technique runs on them.

The output folder: ``sweep.json`` (every case), ``sweep.md`` (the table: mean ± std over seeds,
ratios to AMCL, the crossing where a fused technique stops beating AMCL), ``figures/<name>.png``
(:mod:`tagloc_cli.experiment_sweep_report`) and ``runs/``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli.errors import ParamError, TaglocError
from tagloc_cli.experiment import LOGS, MODES, Case, CaseResult, check_logs, check_maps_and_params
from tagloc_cli.io_utils import atomic_path

# name -> (simulator setting, what it is, unit, lowest, highest)
SIM_SWEEPS: dict[str, tuple[str, str, str, float, float]] = {
    "odom_heading_drift": ("odom.heading_drift_rad_per_m", "odometry heading drift", "rad/m",
                           -0.5, 0.5),
    "odom_slip_rate": ("odom.slip_rate_hz", "wheel slip episodes per second", "Hz", 0.0, 10.0),
    "odom_slip_fraction": ("odom.slip_fraction", "extra travel a slipping wheel reports", "",
                           0.0, 5.0),
    "laser_noise": ("laser.noise_std_m", "laser range noise (std)", "m", 0.0, 1.0),
    "laser_dropout": ("laser.dropout_prob", "laser beams without return", "", 0.0, 0.99),
    "laser_max_range": ("laser.max_range_prob", "spurious max-range readings", "", 0.0, 1.0),
    "laser_mount_yaw": ("laser.mount_yaw_error_deg", "laser mount yaw error", "deg", -30.0, 30.0),
    "motion_blur": ("camera.motion_blur_exposure_ms", "exposure (motion blur)", "ms", 0.0, 200.0),
    "exposure_noise": ("camera.exposure_noise", "per-frame exposure gain error (std)", "",
                       0.0, 1.0),
    "clock_offset": ("camera.clock_offset_ms", "camera clock ahead of the laser's", "ms",
                     -10000.0, 10000.0),
    "frame_drop": ("camera.frame_drop_prob", "camera frames lost", "", 0.0, 0.99),
}
DEFAULT_MAX_CASES = 300


@dataclass(frozen=True)
class Sweep:
    name: str
    values: tuple[float, ...]

    @property
    def kind(self) -> str:
        return "sim" if self.name in SIM_SWEEPS else "replay"


def known_sweeps() -> dict[str, str]:
    """Every sweep name and what it is (with its unit and range)."""
    from tagloc_cli.fusion.degrade import REPLAY_DEGRADATIONS

    out = {}
    for name, (what, unit, lo, hi) in REPLAY_DEGRADATIONS.items():
        out[name] = f"replay: {what} ({lo:g}..{hi:g}{' ' + unit if unit else ''})"
    for name, (key, what, unit, lo, hi) in SIM_SWEEPS.items():
        out[name] = f"simulate ({key}): {what} ({lo:g}..{hi:g}{' ' + unit if unit else ''})"
    return out


def check_sweep(name: str, values: list[Any], where: str = "--sweep") -> Sweep:
    """A named sweep with its values checked (known name, numbers in range, no duplicates)."""
    from tagloc_cli.fusion.degrade import REPLAY_DEGRADATIONS, check_number, check_value

    if name in SIM_SWEEPS:
        _, _, unit, lo, hi = SIM_SWEEPS[name]
        vals = [check_number(name, raw, unit, lo, hi, where) for raw in values]
    elif name in REPLAY_DEGRADATIONS:
        vals = [check_value(name, raw, where) for raw in values]
    else:
        import difflib

        names = sorted(known_sweeps())
        close = difflib.get_close_matches(name, names, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ParamError(f"{where}: {name!r} is not a degradation{hint}; known: {', '.join(names)}")
    if not vals:
        raise ParamError(f"{where} {name}: expected at least one value")
    if len(set(vals)) != len(vals):
        raise ParamError(f"{where} {name}: repeated values in {values!r}")
    if len({f"{v:g}" for v in vals}) != len(vals):
        # case keys and folders name a value by its 6 significant digits
        raise ParamError(f"{where} {name}: values {values!r} are not apart in 6 significant digits "
                         f"({[f'{v:g}' for v in vals]}); the cases would share names")
    return Sweep(name, tuple(vals))


def parse_sweep(text: str) -> Sweep:
    """``NAME=V1,V2,...`` -> a checked :class:`Sweep`."""
    if "=" not in text:
        raise ParamError(f"--sweep {text!r}: expected NAME=V1,V2,... (e.g. tag_map_m=0,0.05,0.1)")
    name, vals = text.split("=", 1)
    return check_sweep(name.strip(), [v for v in vals.replace(" ", "").split(",") if v])


def load_sweep_file(path: Path) -> list[Sweep]:
    """A YAML mapping ``name: [values]`` (or ``sweeps: {name: [values]}``)."""
    from tagloc_cli.io_utils import check_input_file, read_yaml

    check_input_file(path, "sweep file", ParamError)
    data = read_yaml(path, "sweep file", ParamError)
    if isinstance(data, dict) and set(data) == {"sweeps"}:
        data = data["sweeps"]
    if not isinstance(data, dict) or not data:
        raise ParamError(f"sweep file {str(path)!r}: expected a mapping name: [values], got "
                         f"{type(data).__name__}")
    out = []
    for name, vals in data.items():
        if not isinstance(vals, list):
            raise ParamError(f"sweep file {str(path)!r}: {name}: expected a list of values, got "
                             f"{vals!r}")
        out.append(check_sweep(str(name), vals, f"sweep file {str(path)!r}:"))
    return out


# ------------------------------------------------------------------------ cases


@dataclass(frozen=True)
class SweepCase:
    sweep: str
    value: float | None  # None: an AMCL case that stands for every value of a replay sweep
    case: Case

    @property
    def key(self) -> str:
        v = "all" if self.value is None else f"{self.value:g}"
        return f"{self.sweep}={v}/{self.case.name}"


def plan_cases(sweeps: list[Sweep], seeds: int) -> list[SweepCase]:
    out: list[SweepCase] = []
    for sw in sweeps:
        for laser in LOGS:
            for s in range(seeds):
                if sw.kind == "replay":
                    out.append(SweepCase(sw.name, None, Case("amcl", laser, s)))
                for v in sw.values:
                    for mode in MODES:
                        if sw.kind == "replay" and mode == "amcl":
                            continue
                        out.append(SweepCase(sw.name, v, Case(mode, laser, s)))
    return out


def _log_dir(root: Path, sweep: str, value: float) -> Path:
    return root / f"{sweep}={value:g}"


def _write_logs(arg: tuple[str, float, str]) -> str:
    """Engine task: the two corridor logs with one simulator setting changed."""
    from tagloc_cli.sim.config import set_field
    from tagloc_cli.sim.run import simulate
    from tagloc_cli.sim.samples import get_sample

    sweep, value, out = arg
    for laser, name in LOGS.items():
        cfg = get_sample(f"corridor_{laser}").config()
        set_field(cfg, SIM_SWEEPS[sweep][0], value)
        simulate(cfg, Path(out) / name, force=True)
    return out


def _replay(arg: tuple[SweepCase, str, str, str, dict[str, Any]]) -> CaseResult:
    """Engine task: one case (the experiment's own), with its replay-time degradation."""
    from tagloc_cli.experiment import _run_case
    from tagloc_cli.fusion.degrade import Degradation

    sc, sample_dir, maps_dir, runs_dir, extra = arg
    degradation = None
    if sc.value is not None and sc.sweep not in SIM_SWEEPS:
        degradation = Degradation.from_mapping({sc.sweep: sc.value})
    cpu0 = time.process_time()
    res = _run_case(sc.case, sample_dir, maps_dir, runs_dir, extra, degradation=degradation)
    # CPU seconds of the case (replay + evaluation): a load-independent cost on a shared machine
    res.cpu_s = time.process_time() - cpu0
    return res


# ------------------------------------------------------------------------ results


@dataclass
class SweepResult:
    """Every case of a sweep, finished. The table, the crossings and each cell's errors are
    computed once, when first asked (sweep.json, sweep.md, the figures and the CLI all ask)."""

    sweeps: list[Sweep]
    cases: dict[SweepCase, CaseResult]
    seeds: int
    wall_s: float
    jobs: int
    settings: dict[str, Any] = field(default_factory=dict)

    @cached_property
    def _cells(self) -> dict[tuple[str, float | None, str, str], list[float]]:
        """(sweep, value, mode, laser) -> the seeds' mean position errors, in case-key order."""
        cells: dict[tuple[str, float | None, str, str], list[float]] = {}
        for sc, r in sorted(self.cases.items(), key=lambda kv: kv[0].key):
            cells.setdefault((sc.sweep, sc.value, sc.case.mode, sc.case.laser), []).append(r.pos_mean_m)
        return cells

    def errors(self, sweep: Sweep, mode: str, laser: str, value: float) -> np.ndarray:
        """Each seed's mean position error (m) for one cell."""
        want: float | None = None if (sweep.kind == "replay" and mode == "amcl") else value
        return np.array(self._cells.get((sweep.name, want, mode, laser), []))

    def rows(self) -> list[dict[str, Any]]:
        return self._rows

    def crossings(self) -> list[dict[str, Any]]:
        """Per sweep, range and fused technique: the size at which it stops beating AMCL (mean over
        seeds), interpolated linearly between the values around the first crossing; None when it
        beats AMCL at every value, the first value when it never does."""
        return self._crossings

    @cached_property
    def _rows(self) -> list[dict[str, Any]]:
        rows = []
        for sw in self.sweeps:
            for laser in LOGS:
                for v in sw.values:
                    amcl = self.errors(sw, "amcl", laser, v)
                    for mode in MODES:
                        e = self.errors(sw, mode, laser, v)
                        if e.size == 0:
                            continue
                        rows.append({
                            "sweep": sw.name, "value": v, "laser": laser, "mode": mode,
                            "seeds": int(e.size), "pos_mean_m": float(e.mean()),
                            "pos_std_m": float(e.std(ddof=1)) if e.size > 1 else 0.0,
                            "pos_min_m": float(e.min()), "pos_max_m": float(e.max()),
                            "ratio_to_amcl": float(e.mean() / amcl.mean()) if amcl.size else math.nan,
                        })
        return rows

    @cached_property
    def _crossings(self) -> list[dict[str, Any]]:
        out = []
        rows = self._rows
        for sw in self.sweeps:
            for laser in LOGS:
                for mode in MODES[1:]:
                    sel = [r for r in rows if r["sweep"] == sw.name and r["laser"] == laser
                           and r["mode"] == mode]
                    sel.sort(key=lambda r: r["value"])
                    out.append({"sweep": sw.name, "laser": laser, "mode": mode,
                                "stops_beating_amcl_at": _crossing(sel)})
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "settings": self.settings, "seeds": self.seeds, "wall_s": round(self.wall_s, 2),
            "jobs": self.jobs, "sweeps": {s.name: list(s.values) for s in self.sweeps},
            "cases_cpu_s": round(sum(r.cpu_s for r in self.cases.values()), 2),
            "table": self.rows(), "crossings": self.crossings(),
            "cases": [{"key": sc.key, "sweep": sc.sweep, "value": sc.value, "mode": sc.case.mode,
                       "laser": sc.case.laser, "seed": sc.case.seed, "pos_mean_m": r.pos_mean_m,
                       "yaw_mean_rad": r.yaw_mean_rad, "wall_s": r.wall_s,
                       "cpu_s": round(r.cpu_s, 3)}
                      for sc, r in sorted(self.cases.items(), key=lambda kv: kv[0].key)],
        }


def _crossing(sel: list[dict[str, Any]]) -> float | None:
    prev = None
    for r in sel:
        d = r["ratio_to_amcl"] - 1.0
        if d >= 0:
            if prev is None:
                return float(r["value"])
            v0, d0 = prev
            return float(v0 + (r["value"] - v0) * (-d0) / (d - d0))
        prev = (r["value"], d)
    return None


def run_sweep(sweeps: list[Sweep], sample_dir: Path, maps_dir: Path, out_dir: Path, *,
              seeds: int = 5, jobs: int = 1, params: dict[str, Any] | None = None,
              max_cases: int = DEFAULT_MAX_CASES, force: bool = False,
              progress: Callable[[int, int, str], None] | None = None) -> SweepResult:
    """Run every sweep's cases on the local engine into ``out_dir`` (written whole, atomically).

    ``progress(done, total, key)`` after each task (log writing and replays alike)."""
    from tagloc_cli.batch.engines.base import Task, run_tasks
    from tagloc_cli.batch.engines.local_engine import LocalEngine

    if seeds < 1:
        raise ParamError(f"--seeds: expected at least 1, got {seeds}")
    if not sweeps:
        raise ParamError("--sweep: expected at least one NAME=V1,V2,...")
    names = [s.name for s in sweeps]
    if len(set(names)) != len(names):
        raise ParamError(f"--sweep: {sorted({n for n in names if names.count(n) > 1})} swept twice")
    cases = plan_cases(sweeps, seeds)
    if len(cases) > max_cases and not force:
        raise ParamError(f"the sweep would run {len(cases)} cases, more than --max-cases "
                         f"{max_cases}; pass --force or fewer values / --seeds")
    extra = check_maps_and_params(maps_dir, params)
    if any(s.kind == "replay" for s in sweeps):
        check_logs(sample_dir)
    t0 = time.perf_counter()
    done = 0
    n_logs = sum(len(s.values) for s in sweeps if s.kind == "sim")
    total = n_logs + len(cases)
    results: dict[SweepCase, CaseResult] = {}
    with atomic_path(out_dir, directory=True) as tmp, LocalEngine(jobs) as engine:
        logs_root = tmp / "logs"
        log_tasks = [Task(f"logs/{s.name}={v:g}", _write_logs,
                          (s.name, v, str(_log_dir(logs_root, s.name, v))))
                     for s in sweeps if s.kind == "sim" for v in s.values]

        def tick(o: Any) -> None:
            nonlocal done
            done += 1
            if not o.ok:
                raise TaglocError(f"sweep case {o.key}: {o.error}")
            if progress is not None:
                progress(done, total, o.key)

        if log_tasks:
            run_tasks(engine, log_tasks, tick)
        tasks, by_key = [], {}
        for sc in cases:
            logs = (str(_log_dir(logs_root, sc.sweep, sc.value))
                    if sc.sweep in SIM_SWEEPS and sc.value is not None else str(sample_dir))
            runs = tmp / "runs" / sc.key.split("/")[0]
            runs.mkdir(parents=True, exist_ok=True)
            tasks.append(Task(sc.key, _replay, (sc, logs, str(maps_dir), str(runs), extra)))
            by_key[sc.key] = sc
        for key, o in run_tasks(engine, tasks, tick).items():
            results[by_key[key]] = o.value
        res = SweepResult(sweeps, results, seeds, time.perf_counter() - t0, jobs,
                          {"params": extra, "sample_dir": str(sample_dir), "maps_dir": str(maps_dir)})
        (tmp / "sweep.json").write_text(json.dumps(res.to_dict(), indent=2) + "\n")
        from tagloc_cli.experiment_sweep_report import sweep_markdown, write_sweep_figures

        (tmp / "sweep.md").write_text(sweep_markdown(res))
        write_sweep_figures(res, tmp / "figures")
    return res
