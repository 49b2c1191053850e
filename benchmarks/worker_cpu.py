"""CPU seconds of a batch or tune run including its worker processes (Linux).

``/usr/bin/time`` and ``RUSAGE_CHILDREN`` miss the local engine's workers: they are children of
multiprocessing's forkserver, which the driver never waits for. The forkserver reaps them, so
their CPU time lands in its ``cutime`` / ``cstime`` (``/proc/<pid>/stat``) once they have ended
(the engine ends its workers when it closes). :func:`cpu_s` = this process's CPU + its waited-for
children's + the forkserver's and its reaped children's. Ray's workers are not counted.
"""

from __future__ import annotations

import os
import resource


def _forkserver_cpu_s() -> float:
    try:
        from multiprocessing import forkserver

        pid = forkserver._forkserver._forkserver_pid  # type: ignore[attr-defined]
        if not pid:
            return 0.0
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        # after the command's ")": state is field 3, utime..cstime are fields 14-17
        ticks = sum(int(v) for v in fields[11:15])
        return ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, AttributeError, IndexError, ValueError):
        return 0.0


def cpu_s() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime + _forkserver_cpu_s()
