"""Where a replay's time goes, per filter update: log reading and decoding, odometry, scan
preparation, the filter (one block, with its four calls beside it), tag fixes, output writing.

    python benchmarks/replay_profile.py LOG MAP [--tags TAGS] [--initial-pose x,y,yaw|gt]
        [--scan-topic T] [--base-frame F] [--set key=value ...] [--fusion key=value ...]
        [--mcap-out] [--seed 0] [--plain] [--cold]

One replay through :func:`tagloc_cli.replay.replay_to_folder` (the whole of ``tagloc replay``,
into a temporary run folder), in this process. Each stage is timed by wrapping the functions the
replay loop calls (the stage clock around each call). A stage's time is its own: a wrapped call
inside another (the gate's ``Amcl.estimate`` inside ``before_laser``) counts for the inner
stage alone, so the stages add up to the whole. The wrappers cost: with the CPU clock, a
syscall here, about 3 us a call (two clock reads), some 40 ms over a fused replay's 13 000
calls (measured after the runs and printed; each stage's ``timers s`` column is its calls' share):

- read + decode: the time spent getting the next event out of the reader (``odometry_events``),
  with opening the log (its index), the TF pass and the first-stamp passes (``open_log``,
  ``LogReader.tf_buffer``, ``_first_stamp``);
- odometry: ``OdomFeed`` (push, passed, at_scan, ...);
- scan prep: the scan's mount from TF, its usable readings, the LaserObservation, longest reading;
- filter: ``Amcl.begin_update`` / ``predict`` / ``correct_laser`` / ``finish_update`` /
  ``estimate`` (the filter's own cost, issue 17's other half), each also printed alone;
- tags: ``TagFusion.on_event`` (frames kept, detections gathered), ``before_laser`` (fixes: images
  decoded and detected or detections read, poses, the policy), ``bind``, ``segment``;
- output: run.mcap (``RunMcap.update`` / ``ground_truth`` / ``close``) and the run folder's files;
- setup: the map's loading (with its distance field), the filter's construction (its laser
  model's tables: the filter's cost, but once per run);
- loop: everything else inside ``run_replay`` (the event loop itself, map loading, start-up).

Prints, per stage, total seconds, ms per update and share of the whole, then the real-time
factor with and without the filter (the replay's part: the whole minus the filter's). The stages
are timed in the replay thread's CPU time by default (``--clock cpu``: on a shared machine a call's
wall time includes other jobs' turns); the run's wall time and CPU time are both printed. ``--plain``
then times one more replay without the wrappers (the honest wall time; the profile's own overhead
is the difference; the profiled run, being first, also pays most of the one-off costs a CLI run
pays). The profiled run is therefore not a CLI run's cost: the wrappers' installation imports the
modules it wraps (the log readers with rosbags, the filter, the replay loop: some 70 modules,
60-90 ms) before it, which a CLI replay imports inside its run, and the stage timers add their
own cost. ``--cold`` then times one replay without the wrappers in a fresh process (the same
imports before it as here, none of the installation's): what a ``tagloc replay`` process pays
in its replay, the first replay's one-off costs (imports, the ray-cast tables, first touches of
memory) included and no stage timer's.

With ``tag_detect_ahead`` on (a fused replay of a ROS1 bag's images with 2+ cores: the default;
``--fusion tag_detect_ahead=off`` for the serial path) the images are decoded and detected on a
second thread while the replay's thread runs the filter. The stages' CPU clock is then the
replay thread's own (``time.thread_time``, the same as the process's without that thread):
``tags.fixes`` holds the tags' poses, level batches and policy, and the waits for the worker
cost it no CPU; the worker's CPU is printed on its own line. The real-time factor that counts is
then the wall one (``by wall``): ``by CPU`` adds both threads' CPU.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import yaml

TOTALS: dict[str, float] = defaultdict(float)
CALLS: dict[str, int] = defaultdict(int)


# The stages' clock: the replay thread's CPU time by default (on a shared machine the wall time of a
# call includes other jobs' turns; --clock wall for wall time).
CLOCK: list[Callable[[], float]] = [time.thread_time]


# The time of the wrapped calls running now, innermost last: each one's inner wrapped calls'
# time, which its own stage does not count (exclusive times: the stages add up to the whole).
_INNER: list[float] = []


def _book(stage: str, dt: float) -> None:
    """Count a wrapped call of ``dt`` to ``stage``, less its inner wrapped calls' time, and add
    ``dt`` to the enclosing call's inner time (the call's ``_INNER`` entry is popped here)."""
    TOTALS[stage] += dt - _INNER.pop()
    CALLS[stage] += 1
    if _INNER:
        _INNER[-1] += dt


def _timed(stage: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    clock = CLOCK[0]

    def wrapper(*args: Any, **kw: Any) -> Any:
        _INNER.append(0.0)
        t0 = clock()
        try:
            return fn(*args, **kw)
        finally:
            _book(stage, clock() - t0)

    return wrapper


def _timed_iter(stage: str, it: Iterator[Any]) -> Iterator[Any]:
    """``it``'s items, the time spent getting each counted to ``stage`` (as a wrapped call)."""
    clock = CLOCK[0]
    while True:
        _INNER.append(0.0)
        t0 = clock()
        try:
            item = next(it)
        except StopIteration:
            return
        finally:
            _book(stage, clock() - t0)
        yield item


def timer_cost(n: int = 20_000) -> float:
    """What one wrapped call costs beyond the call itself, in seconds of the stage clock (the
    best of three rounds of ``n`` wrapped no-op calls against bare ones; the two clock reads
    are most of it)."""
    def noop() -> None:
        return None

    wrapped = _timed("(calibration)", noop)
    best = float("inf")
    clock = CLOCK[0]
    for _ in range(3):
        t0 = clock()
        for _ in range(n):
            wrapped()
        t1 = clock()
        for _ in range(n):
            noop()
        t2 = clock()
        best = min(best, ((t1 - t0) - (t2 - t1)) / n)
    TOTALS.pop("(calibration)", None)
    CALLS.pop("(calibration)", None)
    return max(best, 0.0)


_ORIGINALS: list[tuple[Any, str, Any]] = []


def _patch(obj: Any, name: str, stage: str) -> None:
    _ORIGINALS.append((obj, name, getattr(obj, name)))
    setattr(obj, name, _timed(stage, getattr(obj, name)))


def uninstall() -> None:
    while _ORIGINALS:
        obj, name, fn = _ORIGINALS.pop()
        setattr(obj, name, fn)


def install() -> None:
    """Wrap what the replay loop calls (module attributes the loop imports at call time)."""
    import tagloc_cli.logs.tf_odometry as tfo
    from tagloc_cli.logs.reader import LogReader
    from tagloc_cli.mcl import Amcl
    from tagloc_cli.replay import loop, outputs
    from tagloc_cli.replay.mcap_out import RunMcap
    from tagloc_cli.replay.odometry import OdomFeed

    events = tfo.odometry_events
    _ORIGINALS.append((tfo, "odometry_events", events))
    tfo.odometry_events = lambda *a, **k: _timed_iter("read + decode", iter(events(*a, **k)))
    import tagloc_cli.logs as logs_pkg

    _patch(logs_pkg, "open_log", "read + decode")
    _patch(LogReader, "tf_buffer", "read + decode")
    _patch(loop, "_first_stamp", "read + decode")
    _patch(loop, "_first_ground_truth", "read + decode")
    for name in ("push", "passed", "beyond_reach", "at_scan", "skip_unbridgeable", "finish"):
        _patch(OdomFeed, name, "odometry")
    for name in ("laser_pose", "has_usable_readings", "laser_observation", "longest_reading", "beam_motion"):
        _patch(loop, name, "scan prep")
    # the worker cache's loader (one replay per process here: always a cold load)
    _patch(loop, "cached_map", "setup: map")
    _patch(Amcl, "__init__", "setup: filter")
    for name in ("begin_update", "predict", "correct_laser", "finish_update", "estimate"):
        _patch(Amcl, name, f"filter.{name}")
    for name in ("update", "ground_truth", "close"):
        _patch(RunMcap, name, "output")
    _patch(outputs, "write_run", "output")
    try:
        from tagloc_cli.fusion.fusion import TagFusion
    except ImportError:  # pragma: no cover - fusion is part of the package
        return
    for name in ("on_event", "bind"):
        _patch(TagFusion, name, "tags.frames")
    for name in ("before_laser", "segment"):
        _patch(TagFusion, name, "tags.fixes")


def _parse_sets(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition("=")
        out[key] = yaml.safe_load(value)
    return out


def replay_once(args: argparse.Namespace) -> tuple[Any, float, float, float]:
    """One replay: its result, wall time, process CPU time, and the CPU time of threads other
    than the replay's (detect ahead's worker)."""
    from tagloc_cli.replay import InitialPose, ReplayConfig, replay_to_folder

    topics = {"scan": args.scan_topic} if args.scan_topic else {}
    cfg = ReplayConfig(Path(args.log), Path(args.map), mode="fused" if args.tags else "amcl",
                       params=_parse_sets(args.set), fusion=_parse_sets(args.fusion),
                       tags_path=Path(args.tags) if args.tags else None, seed=args.seed,
                       initial=InitialPose.parse(args.initial_pose), topics=topics,
                       base_frame=args.base_frame, mcap_out=args.mcap_out)
    with tempfile.TemporaryDirectory() as tmp:
        t0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
        result = replay_to_folder(cfg, Path(tmp) / "run", {})
        cpu_s, own_cpu_s = time.process_time() - c0, time.thread_time() - m0
        return result, time.perf_counter() - t0, cpu_s, cpu_s - own_cpu_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("map")
    ap.add_argument("--tags", help="tag map: a fused replay")
    ap.add_argument("--initial-pose", default=None, help="x,y,yaw or gt (default: gt)")
    ap.add_argument("--scan-topic")
    ap.add_argument("--base-frame")
    ap.add_argument("--set", action="append", default=[], help="filter parameter key=value")
    ap.add_argument("--fusion", action="append", default=[], help="fusion parameter key=value")
    ap.add_argument("--mcap-out", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plain", action="store_true", help="then time one replay without the wrappers")
    ap.add_argument("--cold", action="store_true",
                    help="then time one replay without the wrappers in a fresh process (a CLI run's cold cost)")
    ap.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                    help="the stages' clock: the replay thread's CPU time (default) or wall time")
    ap.add_argument("--cold-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    CLOCK[0] = time.thread_time if args.clock == "cpu" else time.perf_counter

    import tagloc_cli.fusion.fusion
    import tagloc_cli.mcl
    import tagloc_cli.replay.mcap_out  # noqa: F401

    if args.cold_child:  # --cold's fresh process: one replay, no wrappers
        _result, child_wall, child_cpu, _other = replay_once(args)
        print(json.dumps({"wall_s": child_wall, "cpu_s": child_cpu}))
        return
    # install() imports what it wraps (the log readers and rosbags, the filter, the loop): a
    # CLI replay imports those inside its run, the profiled run here before it (printed below)
    n_mods, c0 = len(sys.modules), time.process_time()
    install()
    install_cpu_s, n_mods = time.process_time() - c0, len(sys.modules) - n_mods
    result, wall_s, cpu_s, other_cpu = replay_once(args)
    wall = cpu_s - other_cpu if args.clock == "cpu" else wall_s
    plain = None
    if args.plain:
        uninstall()
        _result, plain_wall, plain_cpu, _other = replay_once(args)
        plain = (plain_wall, plain_cpu)
    cold = None
    if args.cold:
        argv = [a for a in sys.argv[1:] if a not in ("--plain", "--cold")]
        out = subprocess.run([sys.executable, __file__, *argv, "--cold-child"], check=True,
                             capture_output=True, text=True).stdout
        cold = json.loads(out.strip().splitlines()[-1])
    per_call = timer_cost()
    n = max(1, len(result.records))
    dur = result.log_duration_s
    print(f"# {args.log}: {dur:.1f} s of log, {len(result.records)} updates, "
          f"{result.counters.counts.get('scans', 0)} scans, mode {result.config.mode}")
    filt = sum(v for k, v in TOTALS.items() if k.startswith("filter.")) + TOTALS.get("setup: filter", 0.0)
    stages = {k: v for k, v in TOTALS.items() if not k.startswith("filter.")}
    stages["filter (all)"] = filt - TOTALS.get("setup: filter", 0.0)
    stages["loop + rest"] = wall - sum(stages.values())
    calls = {k: v for k, v in CALLS.items() if not k.startswith("filter.")}
    calls["filter (all)"] = sum(v for k, v in CALLS.items() if k.startswith("filter."))
    order = ["setup: map", "setup: filter", "read + decode", "odometry", "scan prep", "filter (all)", "tags.frames",
             "tags.fixes", "output", "loop + rest"]
    # timers s: the stage's wrapped calls times one wrapper's cost (part of it lands in the stage,
    # part around it): how much of a stage with many small calls is the profile's own
    print(f"{'stage':22} {'total s':>8} {'ms/update':>10} {'share':>6} {'calls':>7} {'timers s':>8}")
    for k in order:
        if k in stages:
            v = stages[k]
            c = calls.get(k, 0)
            extra = f" {c:7d} {c * per_call:8.3f}" if c else ""
            print(f"{k:22} {v:8.3f} {1e3 * v / n:10.3f} {100 * v / wall:5.1f}%{extra}")
    for k in sorted(k for k in TOTALS if k.startswith("filter.")):
        v = TOTALS[k]
        c = CALLS.get(k, 0)
        print(f"  {k:20} {v:8.3f} {1e3 * v / n:10.3f} {100 * v / wall:5.1f}% {c:7d} {c * per_call:8.3f}")
    print(f"{'total (' + args.clock + ')':22} {wall:8.3f} {1e3 * wall / n:10.3f}")
    if other_cpu > 0.005:
        print(f"other threads (the images detected ahead): CPU {other_cpu:.3f} s, not in the stages")
    n_calls = sum(CALLS.values())
    print(f"profiled run: wall {wall_s:.3f} s, CPU {cpu_s:.3f} s; x real time by wall {dur / wall_s:.1f}, "
          f"by CPU {dur / cpu_s:.1f}")
    print(f"(its stage timers: {n_calls} calls, {1e6 * per_call:.2f} us each ({args.clock} clock), about "
          f"{n_calls * per_call:.3f} s of it; not in it: the {n_mods} modules the wrappers' installation "
          f"imported before it, CPU {install_cpu_s:.3f} s)")
    print("(the filter: its updates and its construction)")
    print(f"x real time ({args.clock}) of the replay without the filter: {dur / max(wall - filt, 1e-9):.1f}; "
          f"of the filter alone: {dur / max(filt, 1e-9):.1f}")
    if plain:
        pw, pc = plain
        print(f"plain run (no wrappers): wall {pw:.3f} s, CPU {pc:.3f} s; x real time by wall {dur / pw:.1f}, "
              f"by CPU {dur / pc:.1f}")
    if cold:
        cw, cc = cold["wall_s"], cold["cpu_s"]
        print(f"cold run (a fresh process, no wrappers): wall {cw:.3f} s, CPU {cc:.3f} s; x real time by wall "
              f"{dur / cw:.1f}, by CPU {dur / cc:.1f}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
