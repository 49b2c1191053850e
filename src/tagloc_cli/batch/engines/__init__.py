"""Run many independent tasks, each in its own worker process: a local pool or Ray.

Both engines take the same :class:`Task` (a picklable top-level function and its argument) and
give back the same :class:`Outcome`. A task that raises, kills its worker (``os._exit``, a
segfault, the OOM killer) or runs past ``timeout_s`` becomes a failed outcome carrying one line
of error; the other tasks go on.

- :class:`LocalEngine`: one fresh process per task, at most ``jobs`` at a time. A pool
  (``ProcessPoolExecutor``) is broken for good by one crashed worker, and cannot kill one task
  that runs too long; a process per task can. Processes come from a *forkserver* (Linux, macOS)
  that has imported numpy and tagloc once, so starting one costs a fork, not an interpreter
  start-up; elsewhere they are spawned.
- :class:`RayEngine`: the same tasks as Ray tasks (``num_cpus=1``, no retries). With no address
  it starts a local Ray instance with ``jobs`` CPUs; with ``address`` it joins an existing
  cluster (a TCP check with a short timeout first, because ``ray.init`` waits for minutes on an
  address where nothing listens). It keeps at most ``slots`` tasks in flight so that a task's
  timeout runs from (about) its real start, not from its wait in Ray's queue.

As with any multiprocessing code, a script that runs tasks must keep its top level behind
``if __name__ == "__main__":`` (the forkserver imports the driver's main module once).

Workers on other machines must see the task's input paths (logs, maps) at the same place as the
driver: see :mod:`tagloc_cli.batch` for what to do without a shared filesystem. Results come back
to the driver as values (the case's files included), so outputs need no shared filesystem.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import os
import re
import signal
import socket
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from typing import Any

from tagloc_cli.errors import BatchError, TaglocError

#: Modules the forkserver imports once, so each forked worker starts with them loaded.
#: "__main__" (the driver's main module, e.g. the tagloc console script) is otherwise imported
#: again by every worker.
PRELOAD = ["__main__", "numpy", "tagloc_cli.batch.cases", "tagloc_cli.replay", "tagloc_cli.evaluation",
           "tagloc_cli.logs", "tagloc_cli.maps", "tagloc_cli.mcl", "tagloc_cli.fusion", "cv2"]
# Workers run one task on one core: keep numerical libraries from starting thread pools that
# would fight over the same cores (Ray does the same for num_cpus=1 tasks).
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")
ADDRESS_CHECK_TIMEOUT_S = 3.0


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


def _error_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if isinstance(exc, TaglocError):
        return text or type(exc).__name__
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def call_task(fn: Callable[[Any], Any], arg: Any) -> tuple[str, Any, str]:
    """Run one task, catching its exception: ("ok", value, "") or ("error", line, traceback)."""
    try:
        return "ok", fn(arg), ""
    except Exception as exc:
        return "error", _error_line(exc), traceback.format_exc(limit=20)


def _exit_description(code: int | None) -> str:
    if code is None:
        return "worker process ended without a result"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"worker process killed by {name}"
    return f"worker process exited with code {code} before returning a result"


# --------------------------------------------------------------------------- local


def _worker_setup() -> None:
    """One task, one core: OpenCV's own thread pool ignores OMP_NUM_THREADS."""
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - opencv is a dependency
        pass


def _child_main(conn: Connection, fn: Callable[[Any], Any], arg: Any) -> None:
    # Ctrl-C reaches the whole process group: the driver stops the workers itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _worker_setup()
    status, value, detail = call_task(fn, arg)
    try:
        conn.send((status, value, detail))
    except Exception as exc:  # an unpicklable result: say so rather than die silently
        conn.send(("error", f"result could not be sent back: {_error_line(exc)}", ""))
    conn.close()


@dataclass
class _Running:
    task: Task
    proc: Any
    conn: Connection
    start: float
    message: tuple[str, Any, str] | None = None


@contextlib.contextmanager
def _single_thread_env() -> Iterator[None]:
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    for k in THREAD_ENV:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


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


class _SlotEngine(Engine):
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


class LocalEngine(_SlotEngine):
    """At most ``jobs`` worker processes, one per task, on this machine."""

    name = "local"

    def __init__(self, jobs: int | None = None, timeout_s: float | None = None) -> None:
        super().__init__()
        self.slots = jobs if jobs is not None else default_jobs()
        if self.slots < 1:
            raise BatchError(f"--jobs {self.slots}: expected an integer >= 1")
        _check_timeout(timeout_s)
        self.timeout_s = timeout_s
        methods = multiprocessing.get_all_start_methods()
        method = "forkserver" if "forkserver" in methods else "spawn"
        self._ctx: Any = multiprocessing.get_context(method)
        if method == "forkserver":
            self._ctx.set_forkserver_preload(PRELOAD)
        self._running: list[_Running] = []
        t0 = time.perf_counter()
        with _single_thread_env():
            if method == "forkserver":
                # Start the server now (it inherits the single-thread environment) so that its
                # start-up, paid once, is not charged to the first task's timeout.
                from multiprocessing import forkserver

                forkserver.ensure_running()
        self.startup_s = time.perf_counter() - t0

    def _n_running(self) -> int:
        return len(self._running)

    def _launch(self, task: Task) -> None:
        reader, writer = self._ctx.Pipe(duplex=False)
        proc = self._ctx.Process(target=_child_main, args=(writer, task.fn, task.arg),
                                 name=f"tagloc-{task.key}", daemon=True)
        with _single_thread_env():
            proc.start()
        writer.close()  # the child holds its own copy; EOF reaches us when it dies
        self._running.append(_Running(task, proc, reader, time.perf_counter()))

    def poll(self, timeout_s: float | None = None) -> list[Outcome]:
        self._start_queued()
        if not self._running:
            return []
        wait_s = self._wait_s(timeout_s, min(r.start for r in self._running), time.perf_counter())
        handles: list[Any] = []
        for r in self._running:
            handles.append(r.proc.sentinel)
            if r.message is None:
                handles.append(r.conn)
        wait(handles, timeout=wait_s)
        done: list[Outcome] = []
        still: list[_Running] = []
        for r in self._running:
            outcome = self._check(r)
            if outcome is None:
                still.append(r)
            else:
                done.append(outcome)
                self._emit("end", r.task.key, outcome)
        self._running = still
        self._start_queued()
        return done

    def _check(self, r: _Running) -> Outcome | None:
        now = time.perf_counter()
        if r.message is None and r.conn.poll():
            try:
                r.message = r.conn.recv()
            except (EOFError, OSError):
                r.message = None
        if r.message is not None:
            r.proc.join(timeout=5.0)
            if r.proc.is_alive():
                r.proc.kill()
                r.proc.join()
            r.conn.close()
            status, value, detail = r.message
            wall = now - r.start
            if status == "ok":
                return Outcome(r.task.key, True, value=value, wall_s=wall)
            return Outcome(r.task.key, False, error=str(value), detail=detail, wall_s=wall,
                           kind="error")
        if not r.proc.is_alive():
            r.proc.join()
            r.conn.close()
            what = _exit_description(r.proc.exitcode)
            return Outcome(r.task.key, False, error=what, detail=what, wall_s=now - r.start,
                           kind="crash")
        if self.timeout_s is not None and now - r.start >= self.timeout_s:
            r.proc.kill()
            r.proc.join()
            r.conn.close()
            what = f"timed out after {self.timeout_s:g} s (--case-timeout)"
            return Outcome(r.task.key, False, error=what, detail=what, wall_s=now - r.start,
                           kind="timeout")
        return None

    def close(self) -> None:
        self._queue.clear()
        for r in self._running:
            if r.proc.is_alive():
                r.proc.kill()
            r.proc.join()
            r.conn.close()
        self._running = []


def _check_timeout(timeout_s: float | None) -> None:
    if timeout_s is not None and not (math.isfinite(timeout_s) and timeout_s > 0):
        raise BatchError(f"--case-timeout {timeout_s!r}: expected a number of seconds > 0")


# --------------------------------------------------------------------------- Ray


def _ray_call(fn: Callable[[Any], Any], arg: Any) -> tuple[str, Any, str]:
    _worker_setup()
    return call_task(fn, arg)


def _strip_ansi(text: str) -> str:
    return re.sub(r"\x1b\[[0-9;]*m", "", text)


def _ray_error_line(exc: BaseException, ray_error: type) -> str:
    """The useful line of a Ray error: its cause's, or the last line of its traceback text."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException) and not isinstance(cause, ray_error):
        return _error_line(cause)
    lines = [ln.strip() for ln in _strip_ansi(str(exc)).splitlines() if ln.strip()]
    return lines[-1] if lines else type(exc).__name__


def check_address(address: str, timeout_s: float = ADDRESS_CHECK_TIMEOUT_S) -> None:
    """Fail fast on a Ray address where nothing listens (``ray.init`` would wait for minutes)."""
    if address in ("auto", "local"):
        return
    hostport = address.split("://", 1)[1] if "://" in address else address
    host, sep, port_text = hostport.rpartition(":")
    if not sep:
        host, port_text = hostport, "10001" if address.startswith("ray://") else "6379"
    host = host.strip("[]")
    try:
        port = int(port_text)
    except ValueError:
        raise BatchError(f"--address {address!r}: expected HOST:PORT, ray://HOST:PORT or auto") from None
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        if isinstance(exc, socket.timeout | TimeoutError):
            reason = f"no answer within {timeout_s:g} s"
        raise BatchError(f"Ray cluster at --address {address!r} is not reachable ({reason}); "
                         "start it with 'ray start --head' or check the address") from None


class RayEngine(_SlotEngine):
    """The same tasks as Ray tasks, on a local Ray instance or an existing cluster.

    When Ray is already initialised in this process (``ray.is_initialized()``), that instance is
    used and left running; otherwise the engine starts (or joins) one and shuts it down on
    :meth:`close`.
    """

    name = "ray"

    def __init__(self, jobs: int | None = None, timeout_s: float | None = None,
                 address: str | None = None) -> None:
        super().__init__()
        _check_timeout(timeout_s)
        if jobs is not None and jobs < 1:
            raise BatchError(f"--jobs {jobs}: expected an integer >= 1")
        try:
            import ray
        except ImportError:
            raise BatchError("--engine ray needs Ray: pip install 'tagloc[ray]'") from None
        self._ray = ray
        self.timeout_s = timeout_s
        t0 = time.perf_counter()
        self._owned = False
        if address:
            check_address(address)
        if not ray.is_initialized():
            common: dict[str, Any] = {"logging_level": logging.ERROR, "log_to_driver": False}
            if address:
                try:
                    ray.init(address=address, **common)
                except Exception as exc:
                    raise BatchError(f"cannot join the Ray cluster at --address {address!r}: "
                                     f"{_error_line(exc)}") from None
            else:
                n = jobs if jobs is not None else default_jobs()
                try:
                    ray.init(num_cpus=n, include_dashboard=False,
                             # a small store: results are a few hundred kB per case
                             object_store_memory=256 * 1024 * 1024, **common)
                except Exception as exc:
                    raise BatchError(f"cannot start a local Ray instance: {_error_line(exc)}") from None
            self._owned = True
        self.startup_s = time.perf_counter() - t0
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.slots = jobs if jobs is not None else max(1, cpus)
        self._remote = ray.remote(num_cpus=1, max_retries=0)(_ray_call)
        self._running: dict[Any, tuple[Task, float]] = {}

    def _n_running(self) -> int:
        return len(self._running)

    def _launch(self, task: Task) -> None:
        ref = self._remote.remote(task.fn, task.arg)
        self._running[ref] = (task, time.perf_counter())

    def poll(self, timeout_s: float | None = None) -> list[Outcome]:
        ray = self._ray
        self._start_queued()
        if not self._running:
            return []
        first_start = min(s for _, s in self._running.values())
        wait_s = self._wait_s(timeout_s, first_start, time.perf_counter())
        refs = list(self._running)
        ready, _ = ray.wait(refs, num_returns=1, timeout=wait_s)
        if ready:
            ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
        done: list[Outcome] = []
        now = time.perf_counter()
        for ref in ready:
            task, start = self._running.pop(ref)
            done.append(self._fetch(ref, task, now - start))
        if self.timeout_s is not None:
            for ref, (task, start) in list(self._running.items()):
                if now - start >= self.timeout_s:
                    del self._running[ref]
                    with contextlib.suppress(Exception):
                        ray.cancel(ref, force=True)
                    what = f"timed out after {self.timeout_s:g} s (--case-timeout)"
                    done.append(Outcome(task.key, False, error=what, detail=what,
                                        wall_s=now - start, kind="timeout"))
        for o in done:
            self._emit("end", o.key, o)
        self._start_queued()
        return done

    def _fetch(self, ref: Any, task: Task, wall: float) -> Outcome:
        ray = self._ray
        try:
            status, value, detail = ray.get(ref)
        except ray.exceptions.WorkerCrashedError:
            what = "worker process died (Ray WorkerCrashedError)"
            return Outcome(task.key, False, error=what, detail=what, wall_s=wall, kind="crash")
        except ray.exceptions.RayError as exc:
            line = _ray_error_line(exc, ray.exceptions.RayError)
            return Outcome(task.key, False, error=f"Ray: {line}", detail=_strip_ansi(str(exc)),
                           wall_s=wall, kind="crash")
        if status == "ok":
            return Outcome(task.key, True, value=value, wall_s=wall)
        return Outcome(task.key, False, error=str(value), detail=detail, wall_s=wall, kind="error")

    def close(self) -> None:
        ray = self._ray
        self._queue.clear()
        for ref in list(self._running):
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        self._running.clear()
        if self._owned and ray.is_initialized():
            ray.shutdown()
            self._owned = False


@dataclass
class EngineSpec:
    """How to build an engine (what the CLI options say)."""

    engine: str = "local"  # "local" | "ray"
    jobs: int | None = None
    timeout_s: float | None = None
    address: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def check(self) -> None:
        if self.engine not in ("local", "ray"):
            raise BatchError(f"--engine {self.engine!r}: expected 'local' or 'ray'")
        if self.address and self.engine != "ray":
            raise BatchError("--address is for --engine ray")
        if self.jobs is not None and self.jobs < 1:
            raise BatchError(f"--jobs {self.jobs}: expected an integer >= 1")
        _check_timeout(self.timeout_s)
        if self.address:
            check_address(self.address)  # before anything is written

    def build(self) -> Engine:
        self.check()
        if self.engine == "ray":
            return RayEngine(self.jobs, self.timeout_s, self.address)
        return LocalEngine(self.jobs, self.timeout_s)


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


__all__ = [
    "Engine", "EngineEvent", "EngineSpec", "LocalEngine", "Outcome", "RayEngine", "Task",
    "check_address", "default_jobs", "run_tasks",
]
