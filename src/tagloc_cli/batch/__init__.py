"""Fleet scale: ``tagloc batch`` (many replays) and ``tagloc tune`` (parameter search).

A batch is a manifest (:mod:`~tagloc_cli.batch.manifest`) expanded into cases, log x parameter
set x seed (:mod:`~tagloc_cli.batch.cases`). Each case is replay + evaluate in its own worker
process, run by an engine (:mod:`~tagloc_cli.batch.engines`): a local process pool (default) or
Ray (``--engine ray``), with a local Ray instance or an existing cluster (``--address``).
:mod:`~tagloc_cli.batch.tune` searches parameters with Optuna's TPE sampler on the same engines.

Where the files must be (Ray clusters)
--------------------------------------
Every worker opens the logs, maps, tag maps and TUM ground truths itself, **by the absolute path
the driver resolved from the manifest**. On one machine (local engine, local Ray) nothing is
needed. On a cluster every node must see those paths:

- a shared filesystem (NFS, CephFS, a cloud bucket mounted with the same mount point) holding
  the logs and maps at the same path on every node, or
- the same files synced to every node at the same absolute path (``rsync -a logs/ node:$PWD/logs/``
  before the batch), or
- for small data only, Ray's runtime environment: start the cluster or job with
  ``runtime_env={"working_dir": "."}`` and give the manifest with paths *inside* that folder;
  Ray copies the folder to each node (it refuses folders over a few hundred MB).

Every node also needs the same tagloc installed (``pip install 'tagloc[ray]'`` in the same
Python version). Outputs need nothing shared: workers send each case's run files and metrics
back to the driver, which writes ``RESULTS_DIR``.

Results do not depend on the engine: a case's replay is deterministic given its seed, and every
case runs in a fresh single-threaded worker either way.
"""

from __future__ import annotations

from tagloc_cli.batch.cases import CaseSpec, DigestCache, expand_cases, run_case
from tagloc_cli.batch.engines.base import Engine, Outcome, Task, run_tasks
from tagloc_cli.batch.engines.local_engine import LocalEngine
from tagloc_cli.batch.engines.ray_engine import RayEngine
from tagloc_cli.batch.engines.spec import EngineSpec
from tagloc_cli.batch.manifest import Manifest, load_manifest
from tagloc_cli.batch.run import BatchProgress, BatchResult, run_batch

__all__ = [
    "BatchProgress", "BatchResult", "CaseSpec", "DigestCache", "Engine", "EngineSpec",
    "LocalEngine", "Manifest", "Outcome", "RayEngine", "Task", "expand_cases", "load_manifest",
    "run_batch", "run_case", "run_tasks",
]
