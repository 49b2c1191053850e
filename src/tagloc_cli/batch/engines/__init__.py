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

The modules: :mod:`~tagloc_cli.batch.engines.base` (tasks, outcomes, the interface both engines
share, :func:`run_tasks`), :mod:`~tagloc_cli.batch.engines.local_engine`,
:mod:`~tagloc_cli.batch.engines.ray_engine` and :mod:`~tagloc_cli.batch.engines.spec` (building
one from the CLI options). The names below stay importable from ``tagloc_cli.batch.engines``.
"""

from tagloc_cli.batch.engines.base import Engine, EngineEvent, Outcome, Task, call_task, default_jobs, run_tasks
from tagloc_cli.batch.engines.local_engine import PRELOAD, THREAD_ENV, LocalEngine
from tagloc_cli.batch.engines.ray_engine import ADDRESS_CHECK_TIMEOUT_S, RayEngine, check_address
from tagloc_cli.batch.engines.spec import EngineSpec

__all__ = [
    "ADDRESS_CHECK_TIMEOUT_S", "PRELOAD", "THREAD_ENV", "Engine", "EngineEvent", "EngineSpec",
    "LocalEngine", "Outcome", "RayEngine", "Task", "call_task", "check_address", "default_jobs",
    "run_tasks",
]
