"""``run_tune``: search AMCL and tag-fusion parameters with Optuna's TPE sampler.

A trial is one parameter assignment drawn from the search space, applied over one parameter set
of the manifest (the base: nav2's defaults when the set has no overrides) and run on every
tuning log x seed as ordinary batch cases, on the same engines (local pool or Ray). A case's
objective:

- ``mean``: the case's mean position error (m);
- ``rmse``: the case's position RMSE (m);
- ``weighted``: mean position error + ``yaw_weight`` x mean yaw error (m + W * rad).

Each log's figure is a robust aggregate over its seeds (the mean with a divergence penalty, or
the median: :mod:`~tagloc_cli.batch.tune.objective`), and the trial's value the mean over the
logs. Trials run log by log and are pruned after a log where they diverged or fall below
Optuna's MedianPruner (:mod:`~tagloc_cli.batch.tune.search`). A trial with a failed case (or
parameters the filter refuses, such as ``min_particles`` above a sampled ``max_particles``) is
told to Optuna as failed and recorded with its error. Held-out manifests, references and
leave-one-log-out selection: :mod:`~tagloc_cli.batch.tune.generalize`.

Why plain Optuna and not Ray Tune: Ray Tune's unit is a trial running in an actor; here the unit
is a case (a trial is several cases), and the batch engine already gives cases fault tolerance,
timeouts and Ray placement. Ray Tune would add a large dependency (``ray[tune]``: pandas,
pyarrow, ...) for a scheduler this search does not need. The sampler runs in the driver, cases
on the engine.

Determinism: trials are asked in rounds of ``parallel_trials`` and told in trial order once the
round has finished, so the same seed and the same ``parallel_trials`` give the same trials on any
engine and any number of workers (the default ``parallel_trials`` depends on the worker count:
``ceil(workers / cases per trial)``).

The search space (YAML) maps parameter names (nav2 AMCL names, tagloc ``tag_*`` names) to
``{low, high}`` (with ``log: true``, ``int: true``, ``step: S``) or ``{choices: [...]}``.

The modules, in the order a search uses them: :mod:`~tagloc_cli.batch.tune.space` (the search
space), :mod:`~tagloc_cli.batch.tune.objective` (a case's objective, a trial's aggregate),
:mod:`~tagloc_cli.batch.tune.search` (the driver), :mod:`~tagloc_cli.batch.tune.generalize`
(held-out logs, references, cross-validation), :mod:`~tagloc_cli.batch.tune.journal` (the
finished rounds, for ``--resume``), :mod:`~tagloc_cli.batch.tune.results` (progress, trial records,
the result) and :mod:`~tagloc_cli.batch.tune.outputs` (the folder). The names below stay
importable from ``tagloc_cli.batch.tune``.
"""

from tagloc_cli.batch.tune.journal import JOURNAL_VERSION, journal_path
from tagloc_cli.batch.tune.objective import OBJECTIVES, Evaluation, case_objective
from tagloc_cli.batch.tune.outputs import write_tune
from tagloc_cli.batch.tune.results import TrialRecord, TuneProgress, TuneResult
from tagloc_cli.batch.tune.search import match_holdout, run_tune
from tagloc_cli.batch.tune.space import SPACE_KEYS, Dimension, load_space

__all__ = ["JOURNAL_VERSION", "OBJECTIVES", "SPACE_KEYS", "Dimension", "Evaluation", "TrialRecord",
           "TuneProgress", "TuneResult", "case_objective", "journal_path", "load_space", "match_holdout",
           "run_tune", "write_tune"]
