"""What both engines share: a :class:`Task` in, an :class:`Outcome` out, :class:`EngineEvent` as
tasks start and end, the :class:`Engine` interface and the queue of tasks waiting for a slot
(:class:`SlotEngine`), one task's call in a worker (:func:`call_task`, :func:`worker_setup`), and
:func:`run_tasks` (submit every task, wait for all of them)."""

from __future__ import annotations

import math
import os
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from tagloc_cli.errors import BatchError, TaglocError


@dataclass(frozen=True)
class Task:
    """``fn(arg)`` under the name ``key``; ``fn`` must be a module-level function (picklable)."""

    key: str
    fn: Callable[[Any], Any]
    arg: Any


@dataclass
class Outcome:
    key: str
    ok: bool
    value: Any = None
    error: str = ""  # one line
    detail: str = ""  # traceback or exit status, for the case's metrics.json
    wall_s: float = 0.0  # from the task's start (as the engine saw it) to its end
    kind: str = ""  # "" | "error" | "crash" | "timeout" | "cancelled"


@dataclass
class EngineEvent:
    """What an engine reports through ``on_event``: a task started or ended."""

    what: str  # "start" | "end"
    key: str
    outcome: Outcome | None = None


def default_jobs() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def task_share(jobs: int) -> int:
    """Each of ``jobs`` workers' share of the machine's cores (:func:`worker_setup`), at least 1."""
    return max(1, default_jobs() // jobs)


def error_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if isinstance(exc, TaglocError):
        return text or type(exc).__name__
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def call_task(fn: Callable[[Any], Any], arg: Any) -> tuple[str, Any, str]:
    """Run one task, catching its exception: ("ok", value, "") or ("error", line, traceback)."""
    try:
        return "ok", fn(arg), ""
    except Exception as exc:
        return "error", error_line(exc), traceback.format_exc(limit=20)


def worker_setup(cores: int = 1) -> None:
    """One task, ``cores`` cores (the machine's divided by the jobs): OpenCV's own thread pool
    ignores OMP_NUM_THREADS, and a fused replay detects ahead on a second thread only with two
    cores to itself (``tag_detect_ahead`` auto: fusion.detect_ahead)."""
    from tagloc_cli.fusion.detect_ahead import set_task_cores

    set_task_cores(cores)
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - opencv is a dependency
        pass


class Engine:
    """Submit tasks, then :meth:`poll` for their outcomes until :attr:`busy` is false."""

    name = "engine"
    slots: int = 1
    startup_s: float = 0.0

    def __init__(self) -> None:
        self.on_event: Callable[[EngineEvent], None] | None = None

    def submit(self, task: Task) -> None:
        raise NotImplementedError

    def poll(self, timeout_s: float | None = None) -> list[Outcome]:
        raise NotImplementedError

    @property
    def busy(self) -> bool:
        raise NotImplementedError

    def close(self) -> None:
        """Stop every running task (their outcomes are lost) and release the workers."""

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _emit(self, what: str, key: str, outcome: Outcome | None = None) -> None:
        if self.on_event is not None:
            self.on_event(EngineEvent(what, key, outcome))


class SlotEngine(Engine):
    """What both engines share: submitted tasks wait in a FIFO queue and start, in order,
    whenever fewer than ``slots`` run; :meth:`poll` waits no longer than the earliest running
    task's ``timeout_s`` deadline. Subclasses keep their running tasks and say how to start one."""

    timeout_s: float | None = None

    def __init__(self) -> None:
        super().__init__()
        self._queue: deque[Task] = deque()

    def _n_running(self) -> int:
        raise NotImplementedError

    def _launch(self, task: Task) -> None:
        """Start ``task`` now and record it as running."""
        raise NotImplementedError

    @property
    def busy(self) -> bool:
        return bool(self._queue) or self._n_running() > 0

    def submit(self, task: Task) -> None:
        self._queue.append(task)

    def _start_queued(self) -> None:
        while self._queue and self._n_running() < self.slots:
            task = self._queue.popleft()
            self._launch(task)
            self._emit("start", task.key)

    def _wait_s(self, timeout_s: float | None, first_start: float, now: float) -> float | None:
        """How long :meth:`poll` may block: ``timeout_s``, cut at the first task deadline."""
        if self.timeout_s is None:
            return timeout_s
        left = max(0.0, first_start + self.timeout_s - now)
        return left if timeout_s is None else min(timeout_s, left)


def check_timeout(timeout_s: float | None) -> None:
    if timeout_s is not None and not (math.isfinite(timeout_s) and timeout_s > 0):
        raise BatchError(f"--case-timeout {timeout_s!r}: expected a number of seconds > 0")


def run_tasks(engine: Engine, tasks: list[Task],
              on_outcome: Callable[[Outcome], None] | None = None) -> dict[str, Outcome]:
    """Submit every task, wait for all of them; outcomes by key (``on_outcome`` as they end)."""
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise ValueError("task keys must be unique")
    for t in tasks:
        engine.submit(t)
    out: dict[str, Outcome] = {}
    while engine.busy:
        for o in engine.poll(timeout_s=0.5):
            out[o.key] = o
            if on_outcome is not None:
                on_outcome(o)
    return out
