"""Image frames detected ahead on a worker thread (``tag_detect_ahead``), while the replay's own
thread runs the filter.

PERF: a fused replay of images spends about half its time in the AprilTag library's C detector
(~4.5 ms a 640x480 frame, decimate 1), which releases the GIL (pupil-apriltags calls it through
ctypes). The frames the filter's updates will use are foreseen (:mod:`.ahead`), so a second
thread can decode and detect them (``ImageSource.detect_frame``: OpenCV's decoder and the
library, both without the GIL) in their order while the first one corrects the filter with the
scans. The replay thread takes the detections in the same order, in chunks, and does the rest
as without the worker: each tag's checks and pose, one level batch a chunk
(:meth:`.fixes.FrameFixes._build`), and each frame's counter operations when it reaches the
frame. Every output is the serial path's: a frame's detections do not depend on the thread or
the time they are found in (the detector is deterministic and draws no random numbers), and a
frame's observations do not depend on its batch.

Memory stays bounded: the worker runs at most :data:`AHEAD_FRAMES` results ahead of the
replay thread (a result is a frame's detections, a few KB; the decoded image is dropped once
detected).

It pays only with a core to spare: on corridor_low (2 cores) 65-74x real time in the runs that
had one against 47-59x without the worker; with every core busy the two measure the same (the
worker then costs some 5-10 % more CPU). The detector's own ``nthreads=2`` was slower in every
run (its own pool waits for a core as well).

``auto`` (the default) turns the worker on when the process has two cores or more to itself
(not in a batch, experiment or tune worker that runs one task per core: :func:`set_task_cores`,
called by those workers, where the second thread would only take a core from the next task)
and the machine has one to spare: the 1-minute load average below the cores less half a core,
as ``make -l`` reads it. Measured on corridor_low (2 cores, alternating CLI runs whose own loop
added ~1 to the load): the worker took the factor from ~50x to 60-74x in most runs at a load
below ~2.3, and lost 2-30 % above ~2.5. With every core busy its two threads hand the GIL and the frames to each
other, and each hand-over waits for a core. The load changes only the speed, never an output.
"""

from __future__ import annotations

import os
import threading
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

#: The most frames detected ahead and not taken yet (the worker waits beyond it). At least the
#: largest chunk (:data:`MAX_CHUNK`), so that the worker detects the next chunk while the replay
#: thread uses the one it took.
AHEAD_FRAMES = 32
#: Chunks the replay thread takes and refines at once grow 1, 2, 4, ... up to this: a small first
#: chunk starts the replay early; larger ones pay the level batch's fixed cost (~2.5 ms a batch,
#: measured on corridor_low) fewer times.
MAX_CHUNK = 32

_task_cores: int | None = None  # set by one-task-per-core workers (set_task_cores)


def set_task_cores(cores: int | None) -> None:
    """The cores this process may use for one task (a batch, experiment or tune worker: the
    machine's cores divided by the jobs); None: the process's own CPU affinity."""
    global _task_cores
    _task_cores = None if cores is None else max(1, int(cores))


def task_cores() -> int:
    """The cores a replay of this process may use (:func:`set_task_cores`, else the affinity)."""
    if _task_cores is not None:
        return _task_cores
    from tagloc_cli.batch.engines.base import default_jobs  # (the affinity, as batch reads it)

    return default_jobs()


def spare_core(cores: int) -> bool:
    """True when the machine's 1-minute load average leaves this process a core beyond its own
    (below ``cores - 0.5``); True where the load average is unknown."""
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # pragma: no cover - not a Unix
        return True
    return load < cores - 0.5


def wanted(mode: str) -> bool:
    """``tag_detect_ahead`` resolved: ``on``, ``off``, or ``auto`` (on with 2+ cores to use and
    one of them to spare: :func:`spare_core`)."""
    if mode == "auto":
        cores = task_cores()
        return cores >= 2 and spare_core(cores)
    return mode == "on"


class DetectAhead:
    """``work(ev)`` for each of ``events`` in order, on one worker thread, at most ``ahead``
    results waiting; :meth:`take` hands them over in the same order, :meth:`close` stops and
    joins the worker (call it on every path: the replay does, in its ``finally``).

    An exception of ``work`` (a :class:`~tagloc_cli.errors.TaglocError` or any other) ends the
    worker and is raised, the same object, by the :meth:`take` that reaches its frame."""

    def __init__(self, work: Callable[[Any], Any], events: Sequence[Any], ahead: int | None = None) -> None:
        self._work = work
        self.events = list(events)  # (read by FrameFixes: the frames of each result taken)
        self._ahead = max(1, int(AHEAD_FRAMES if ahead is None else ahead))
        self._cond = threading.Condition()
        self._done: deque[tuple[bool, Any]] = deque()  # (ok, result or exception), in order
        self._stop = False
        self.taken = 0  # results handed over
        self._thread = threading.Thread(target=self._run, name="tagloc-detect-ahead", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        for ev in self.events:
            with self._cond:
                while len(self._done) >= self._ahead and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
            try:
                item: tuple[bool, Any] = (True, self._work(ev))
            except BaseException as exc:  # handed to the replay thread, raised there
                item = (False, exc)
            with self._cond:
                if self._stop:
                    return
                self._done.append(item)
                self._cond.notify_all()
            if not item[0]:
                return

    def take(self, n: int) -> list[Any]:
        """The results of the next ``n`` events, waiting for the worker as needed; RuntimeError
        once closed (by :meth:`close`, or by the take that raised the worker's error)."""
        if self.taken + n > len(self.events):
            raise ValueError(f"take({n}): {len(self.events) - self.taken} events left")
        out = []
        for _ in range(n):
            with self._cond:
                while not self._done and not self._stop:
                    self._cond.wait()
                if not self._done:  # closed: no result will come (close() dropped the queue)
                    raise RuntimeError("detect-ahead pipe closed")
                ok, value = self._done.popleft()
                self._cond.notify_all()
            if not ok:
                self.close()
                raise value
            out.append(value)
            self.taken += 1
        return out

    def close(self) -> None:
        """Stop the worker (after the frame it is on) and join it; results not taken are lost."""
        with self._cond:
            self._stop = True
            self._done.clear()
            self._cond.notify_all()
        self._thread.join()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()
