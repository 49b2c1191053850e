"""``tagloc tune MANIFEST.yaml --space SPACE.yaml --trials N --out DIR``: parameter search.

Optuna's TPE sampler (seeded) proposes AMCL / tag-fusion parameters; each trial replays the
manifest's logs x seeds on the batch engines (local pool or Ray) and scores the mean objective.
DIR gets ``best_params.yaml`` (a nav2 parameters file: ``amcl: ros__parameters:``, fusion under
``tagloc:``), ``trials.csv``, ``objective.png``, ``importance.png`` and ``summary.json``.
Needs the ``tune`` extra (``pip install 'tagloc[tune]'``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from tagloc_cli.cli.common import err, out, print_warning, user_errors


def _v(x: float | None) -> str:
    return "-" if x is None else f"{x:.4f}"


def tune_command(manifest_path: Path, space_path: Path, trials: int, out_dir: Path,
                 objective: str, yaw_weight: float, holdout: list[str], engine: str,
                 jobs: int | None, address: str | None, case_timeout: float | None, seed: int,
                 set_name: str | None, parallel_trials: int | None, force: bool,
                 quiet: bool, resume: bool = False) -> None:
    from tagloc_cli.batch.engines.spec import EngineSpec
    from tagloc_cli.batch.manifest import load_manifest
    from tagloc_cli.batch.tune.journal import journal_path
    from tagloc_cli.batch.tune.space import load_space
    from tagloc_cli.cli.common import check_output_path
    from tagloc_cli.errors import BatchError

    with user_errors():
        spec = EngineSpec(engine=engine, jobs=jobs, timeout_s=case_timeout, address=address)
        spec.check()
        check_output_path(out_dir, force, "tune folder")
        manifest = load_manifest(manifest_path)
        name = set_name or next(iter(manifest.sets))
        if name not in manifest.sets:
            raise BatchError(f"--set {name!r} is not a parameter set of the manifest; sets: "
                             f"{list(manifest.sets)}")
        base = manifest.sets[name]
        space = load_space(space_path, base.mapping, base.mode)
        kwargs: dict[str, Any] = dict(trials=trials, objective=objective, yaw_weight=yaw_weight,
                      holdout=holdout, engine=spec, seed=seed, set_name=name,
                      parallel_trials=parallel_trials, force=force, resume=resume)
        try:
            result = _run(manifest, space, out_dir, kwargs, quiet, trials)
        except KeyboardInterrupt:
            j = journal_path(out_dir)
            if j.exists():
                print_warning(f"interrupted; the finished trials are in {str(j)!r}: the same command with "
                              "--resume continues the search")
            raise typer.Exit(code=130) from None
        _print_result(result, objective, out_dir, quiet)


def _run(manifest: Any, space: Any, out_dir: Path, kwargs: dict[str, Any], quiet: bool, trials: int) -> Any:
    from tagloc_cli.batch.tune.results import TuneProgress
    from tagloc_cli.batch.tune.search import run_tune
    from tagloc_cli.cli.batch_cmd import progress_display

    if quiet:
        return run_tune(manifest, space, out_dir, **kwargs)
    prog = progress_display("tune")
    with prog:
        task = prog.add_task("tune", total=trials, failed=0, running=0, note="")

        def on_progress(p: TuneProgress) -> None:
            note = f"best {_v(p.best_value)} (baseline {_v(p.baseline_value)})"
            if p.stage == "holdout":
                note += ", holdout"
            prog.update(task, completed=p.trials_done, failed=p.trials_failed,
                        running=p.cases_running, note=note)

        return run_tune(manifest, space, out_dir, progress=on_progress, **kwargs)


def _print_result(result: Any, objective: str, out_dir: Path, quiet: bool) -> None:
    if not quiet:
        t = Table(title=f"tagloc tune: {len(result.trials)} trials ({objective}), "
                  f"set {result.base_set!r}, {result.wall_s:.0f} s", title_justify="left")
        for col in ("", "objective", "pos mean (m)", "pos RMSE (m)", "yaw mean (rad)"):
            t.add_column(col, justify="left" if not col else "right")
        rows = [("baseline", result.baseline), (f"best (trial {result.best.number})",
                                                result.best.evaluation)]
        if result.holdout_baseline is not None and result.holdout_best is not None:
            rows += [("holdout, baseline", result.holdout_baseline),
                     ("holdout, best", result.holdout_best)]
        for label, e in rows:
            t.add_row(label, _v(e.value), _v(e.pos_mean), _v(e.pos_rmse), _v(e.yaw_mean))
        out.print(t)
        for label, e in rows:
            if e.error:
                print_warning(f"{label}: {e.error}")
        if result.importance:
            top = ", ".join(f"{k} {v:.2f}" for k, v in list(result.importance.items())[:5])
            err.print(f"importance: {top}", highlight=False)
    out.print(str(out_dir / "best_params.yaml"), highlight=False, soft_wrap=True)


def register(app: typer.Typer) -> None:
    @app.command("tune")
    def tune(
        manifest: Annotated[Path, typer.Argument(help="Batch manifest: logs, parameter sets, seeds.")],
        space: Annotated[Path, typer.Option(
            "--space", help="Search space YAML: name: {low, high[, log, int, step]} or "
            "{choices: [...]}.")],
        out_dir: Annotated[Path, typer.Option("--out", help="Folder to write the results into.")],
        trials: Annotated[int, typer.Option("--trials", help="Number of trials.")] = 40,
        objective: Annotated[str, typer.Option(
            "--objective", help="mean (position error), rmse, or weighted (mean + W * yaw "
            "mean).")] = "mean",
        yaw_weight: Annotated[float, typer.Option(
            "--yaw-weight", help="W of --objective weighted, metres per radian.")] = 1.0,
        holdout: Annotated[list[str] | None, typer.Option(
            "--holdout", help="A manifest log (path, name or glob) kept out of the search and "
            "replayed with the best parameters; repeat for more.")] = None,
        engine: Annotated[str, typer.Option("--engine", help="local or ray.")] = "local",
        jobs: Annotated[int | None, typer.Option(
            "--jobs", "-j", help="Cases at a time (default: the number of cores).")] = None,
        address: Annotated[str | None, typer.Option(
            "--address", help="Ray cluster address (default: a local Ray instance).")] = None,
        case_timeout: Annotated[float | None, typer.Option(
            "--case-timeout", help="Seconds a case may run; past it the trial fails.")] = None,
        seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the TPE sampler.")] = 0,
        set_name: Annotated[str | None, typer.Option(
            "--set", help="Parameter set of the manifest to start from (default: the first).")] = None,
        parallel_trials: Annotated[int | None, typer.Option(
            "--parallel-trials", help="Trials asked at once (default: enough to fill the "
            "workers). Same seed and value: same trials.")] = None,
        force: Annotated[bool, typer.Option(
            "--force", help="Overwrite the --out folder (and drop an interrupted search's journal).")] = False,
        resume: Annotated[bool, typer.Option(
            "--resume", help="Continue an interrupted search from OUT.journal.jsonl (same options); its "
            "trials are not run again.")] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress, no table.")] = False,
    ) -> None:
        """Tune AMCL / tag-fusion parameters over a manifest's logs with Optuna (TPE)."""
        tune_command(manifest, space, trials, out_dir, objective, yaw_weight, holdout or [],
                     engine, jobs, address, case_timeout, seed, set_name, parallel_trials, force,
                     quiet, resume)
