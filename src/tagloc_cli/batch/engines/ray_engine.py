"""The Ray engine: the same tasks as Ray tasks (``num_cpus=1``, no retries) on a local Ray instance
or an existing cluster, at most ``slots`` in flight; :func:`check_address` fails fast where no
cluster listens."""

from __future__ import annotations

import contextlib
import logging
import re
import socket
import time
from collections.abc import Callable
from typing import Any

from tagloc_cli.batch.engines.base import (
    Outcome,
    SlotEngine,
    Task,
    call_task,
    check_timeout,
    default_jobs,
    error_line,
    worker_setup,
)
from tagloc_cli.errors import BatchError

ADDRESS_CHECK_TIMEOUT_S = 3.0


def _ray_call(fn: Callable[[Any], Any], arg: Any) -> tuple[str, Any, str]:
    worker_setup()
    return call_task(fn, arg)


def _strip_ansi(text: str) -> str:
    return re.sub(r"\x1b\[[0-9;]*m", "", text)


def _ray_error_line(exc: BaseException, ray_error: type) -> str:
    """The useful line of a Ray error: its cause's, or the last line of its traceback text."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException) and not isinstance(cause, ray_error):
        return error_line(cause)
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


class RayEngine(SlotEngine):
    """The same tasks as Ray tasks, on a local Ray instance or an existing cluster.

    When Ray is already initialised in this process (``ray.is_initialized()``), that instance is
    used and left running; otherwise the engine starts (or joins) one and shuts it down on
    :meth:`close`.
    """

    name = "ray"

    def __init__(self, jobs: int | None = None, timeout_s: float | None = None,
                 address: str | None = None) -> None:
        super().__init__()
        check_timeout(timeout_s)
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
                                     f"{error_line(exc)}") from None
            else:
                n = jobs if jobs is not None else default_jobs()
                try:
                    # address="local": a fresh instance of our own. Without it ray.init joins
                    # whatever cluster file a stopped 'ray start' left behind, and then refuses
                    # num_cpus ("When connecting to an existing cluster, ...").
                    ray.init(address="local", num_cpus=n, include_dashboard=False,
                             # a small store: results are a few hundred kB per case
                             object_store_memory=256 * 1024 * 1024, **common)
                except Exception as exc:
                    raise BatchError(f"cannot start a local Ray instance: {error_line(exc)}") from None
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
