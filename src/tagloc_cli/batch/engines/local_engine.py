"""The local engine: ``jobs`` long-lived worker processes on this machine (forked from a forkserver
that has imported numpy and tagloc once), each running tasks one after another, so that what a
task builds from files alone (the map, its tables: :mod:`tagloc_cli.worker_cache`) is built once
per worker, not once per task. A crashed worker or a task past its timeout ends that task only:
the worker is replaced by a fresh one for the next task."""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

from tagloc_cli.batch.engines.base import (
    Outcome,
    SlotEngine,
    Task,
    call_task,
    check_timeout,
    default_jobs,
    error_line,
    task_share,
    worker_setup,
)
from tagloc_cli.errors import BatchError

#: Modules the forkserver imports once, so each forked worker starts with them loaded.
#: "__main__" (the driver's main module, e.g. the tagloc console script) is otherwise imported
#: again by every worker.
PRELOAD = ["__main__", "numpy", "tagloc_cli.batch.cases", "tagloc_cli.replay", "tagloc_cli.evaluation",
           "tagloc_cli.logs", "tagloc_cli.maps", "tagloc_cli.mcl", "tagloc_cli.fusion", "cv2"]
# Workers run one task on one core: keep numerical libraries from starting thread pools that
# would fight over the same cores (Ray does the same for num_cpus=1 tasks).
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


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


def _worker_main(conn: Connection, cores: int = 1) -> None:
    """A worker's loop: ``(fn, arg)`` in, ``(status, value, detail)`` out, until ``None`` or EOF."""
    # Ctrl-C reaches the whole process group: the driver stops the workers itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    worker_setup(cores)
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            break  # the driver has gone
        if job is None:
            break
        fn, arg = job
        status, value, detail = call_task(fn, arg)
        try:
            conn.send((status, value, detail))
        except Exception as exc:  # an unpicklable result: say so rather than die silently
            conn.send(("error", f"result could not be sent back: {error_line(exc)}", ""))
        del job, fn, arg, value  # the task's data is not kept alive until the next task
    conn.close()


@dataclass
class _Worker:
    proc: Any
    conn: Connection
    tasks_done: int = 0


@dataclass
class _Running:
    task: Task
    worker: _Worker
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


class LocalEngine(SlotEngine):
    """``jobs`` long-lived worker processes on this machine, one task at a time each."""

    name = "local"

    def __init__(self, jobs: int | None = None, timeout_s: float | None = None) -> None:
        super().__init__()
        self.slots = jobs if jobs is not None else default_jobs()
        if self.slots < 1:
            raise BatchError(f"--jobs {self.slots}: expected an integer >= 1")
        check_timeout(timeout_s)
        self.timeout_s = timeout_s
        methods = multiprocessing.get_all_start_methods()
        method = "forkserver" if "forkserver" in methods else "spawn"
        self._ctx: Any = multiprocessing.get_context(method)
        if method == "forkserver":
            self._ctx.set_forkserver_preload(PRELOAD)
        self._running: list[_Running] = []
        self._idle: list[_Worker] = []
        self.workers_started = 0  # worker processes started so far (tests: they are reused)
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

    def _new_worker(self) -> _Worker:
        conn, child = self._ctx.Pipe(duplex=True)
        cores = task_share(self.slots)
        proc = self._ctx.Process(target=_worker_main, args=(child, cores), name="tagloc-worker",
                                 daemon=True)
        with _single_thread_env():
            proc.start()
        child.close()  # the child holds its own end; EOF reaches us when it dies
        self.workers_started += 1
        return _Worker(proc, conn)

    def _launch(self, task: Task) -> None:
        worker = None
        while self._idle and worker is None:
            worker = self._idle.pop()
            if not worker.proc.is_alive():  # died while idle: not the next task's fault
                self._retire(worker)
                worker = None
        if worker is None:
            worker = self._new_worker()
        start = time.perf_counter()
        # a worker dying between the check above and this send: seen in _check, as a crash
        with contextlib.suppress(BrokenPipeError, EOFError, OSError):
            worker.conn.send((task.fn, task.arg))
        self._running.append(_Running(task, worker, start))

    def _retire(self, worker: _Worker) -> None:
        """End a worker that has no task (or whose task is being abandoned)."""
        if worker.proc.is_alive():
            worker.proc.kill()
        worker.proc.join()
        worker.conn.close()

    def poll(self, timeout_s: float | None = None) -> list[Outcome]:
        self._start_queued()
        if not self._running:
            return []
        wait_s = self._wait_s(timeout_s, min(r.start for r in self._running), time.perf_counter())
        handles: list[Any] = []
        for r in self._running:
            handles.append(r.worker.proc.sentinel)
            if r.message is None:
                handles.append(r.worker.conn)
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
        w = r.worker
        if r.message is None and w.conn.poll():
            try:
                r.message = w.conn.recv()
            except (EOFError, OSError):
                r.message = None
        if r.message is not None:
            w.tasks_done += 1
            self._idle.append(w)  # the worker waits for the next task
            status, value, detail = r.message
            wall = now - r.start
            if status == "ok":
                return Outcome(r.task.key, True, value=value, wall_s=wall)
            return Outcome(r.task.key, False, error=str(value), detail=detail, wall_s=wall,
                           kind="error")
        if not w.proc.is_alive():
            self._retire(w)
            what = _exit_description(w.proc.exitcode)
            return Outcome(r.task.key, False, error=what, detail=what, wall_s=now - r.start,
                           kind="crash")
        if self.timeout_s is not None and now - r.start >= self.timeout_s:
            self._retire(w)
            what = f"timed out after {self.timeout_s:g} s (--case-timeout)"
            return Outcome(r.task.key, False, error=what, detail=what, wall_s=now - r.start,
                           kind="timeout")
        return None

    def close(self) -> None:
        self._queue.clear()
        for r in self._running:
            self._retire(r.worker)
        self._running = []
        for w in self._idle:
            with contextlib.suppress(BrokenPipeError, OSError):
                w.conn.send(None)  # a clean exit: the worker ends its loop
        for w in self._idle:
            w.proc.join(timeout=5.0)
            self._retire(w)
        self._idle = []
