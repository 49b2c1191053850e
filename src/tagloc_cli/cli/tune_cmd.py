"""``tagloc tune MANIFEST.yaml --space SPACE.yaml --trials N --out DIR``: parameter search.

Optuna's TPE sampler (seeded) proposes AMCL / tag-fusion parameters; each trial replays the
manifest's logs x seeds on the batch engines (local pool or Ray), log by log (pruned after a log
where it diverged or is worse than the median), and scores each log's seeds robustly (mean with
a divergence penalty, or median). Held-out logs (--holdout, --holdout-manifest), --cv and a
reference (--reference-errors) put the result beside what it gives on logs it never saw.
Off a terminal, one stderr line per finished trial.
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
                 options: dict[str, Any], engine: str, jobs: int | None, address: str | None,
                 case_timeout: float | None, force: bool, quiet: bool) -> None:
    from tagloc_cli.batch.engines.spec import EngineSpec
    from tagloc_cli.batch.manifest import load_manifest
    from tagloc_cli.batch.tune.generalize import load_reference_errors
    from tagloc_cli.batch.tune.journal import journal_path
    from tagloc_cli.batch.tune.space import load_space, space_warnings
    from tagloc_cli.cli.common import check_output_path
    from tagloc_cli.errors import BatchError

    with user_errors():
        spec = EngineSpec(engine=engine, jobs=jobs, timeout_s=case_timeout, address=address)
        spec.check()
        if options["seeds"] is not None and options["seeds"] < 1:
            raise BatchError(f"--seeds {options['seeds']}: expected an integer >= 1 (runs per log in each trial)")
        check_output_path(out_dir, force, "tune folder", folder=True,
                          inputs=(manifest_path, space_path))
        manifest = load_manifest(manifest_path)
        name = options["set_name"] or next(iter(manifest.sets))
        if name not in manifest.sets:
            raise BatchError(f"--set {name!r} is not a parameter set of the manifest; sets: "
                             f"{list(manifest.sets)}")
        base = manifest.sets[name]
        space = load_space(space_path, base.mapping, base.mode)
        kwargs: dict[str, Any] = {k: v for k, v in options.items()
                                  if k not in ("holdout_manifest", "reference_errors", "set_name")}
        kwargs.update(set_name=name, engine=spec, force=force)
        if options["holdout_manifest"] is not None:
            kwargs["holdout_manifest"] = load_manifest(options["holdout_manifest"])
        if options["reference_errors"] is not None:
            kwargs["reference"] = load_reference_errors(options["reference_errors"])
        if options["set_name"] is None and len(manifest.sets) > 1:
            # the help says "default: the first"; with several sets, which one is said (E11)
            print_warning(f"tuning from parameter set {name!r}, the first of the manifest's "
                          f"{list(manifest.sets)}; choose another with --set")
        for w in space_warnings(space, base.filter_params, base.fusion_params):
            print_warning(w)
        from tagloc_cli.batch.cases import tag_map_warnings

        # the tuning and held-out logs' tag maps, with the set tuned (as its trials replay them)
        held = kwargs.get("holdout_manifest")
        for w in tag_map_warnings(manifest.logs + ([] if held is None else held.logs), [base]):
            print_warning(w)
        try:
            result = _run(manifest, space, out_dir, kwargs, quiet, trials)
        except KeyboardInterrupt:
            j = journal_path(out_dir)
            if j.exists():
                print_warning(f"interrupted; the finished trials are in {str(j)!r}: the same command with "
                              "--resume continues the search")
            raise typer.Exit(code=130) from None
        _print_result(result, options["objective"], out_dir, quiet)


def trial_line(r: Any, p: Any) -> str:
    """The line a finished trial prints when stderr is not a terminal."""
    e = r.evaluation
    if r.state == "complete":
        what = f"{e.value:.4f}" + (f" ({e.n_diverged} diverged)" if e.n_diverged else "")
    elif r.state == "pruned":
        why = "a seed diverged" if r.prune_reason == "diverged" else "worse than the median"
        what = f"pruned after {r.pruned_after} ({why})"
    else:
        what = f"failed: {e.error.split(';')[0]}"
    if r.role:
        what += f" (the {r.role})"
    m, sec = divmod(int(p.elapsed_s), 60)
    # The trial's own number (0 = the defaults), as the table, trials.csv and best_params say.
    return (f"tune: trial {r.number} ({r.number + 1} of {p.trials_total}) {what}; best {_v(p.best_value)} "
            f"(defaults {_v(p.baseline_value)}); {m}m{sec:02d}s")


def _run(manifest: Any, space: Any, out_dir: Path, kwargs: dict[str, Any], quiet: bool, trials: int) -> Any:
    from tagloc_cli.batch.tune.results import TuneProgress
    from tagloc_cli.batch.tune.search import run_tune
    from tagloc_cli.cli.batch_cmd import progress_display
    from tagloc_cli.cli.common import progress_lines

    if quiet:
        return run_tune(manifest, space, out_dir, trials=trials, **kwargs)
    if progress_lines():  # a log, not a terminal: one line per finished trial
        def on_line(p: TuneProgress) -> None:
            for r in p.finished:
                err.print(trial_line(r, p), markup=False, highlight=False, soft_wrap=True)

        return run_tune(manifest, space, out_dir, trials=trials, progress=on_line, **kwargs)
    prog = progress_display("tune")
    with prog:
        task = prog.add_task("tune", total=trials, failed=0, running=0, note="")

        def on_progress(p: TuneProgress) -> None:
            note = f"best {_v(p.best_value)} (defaults {_v(p.baseline_value)})"
            if p.trials_pruned:
                note += f", {p.trials_pruned} pruned"
            if p.stage == "holdout":
                note += ", held-out logs"
            prog.update(task, completed=p.trials_done, failed=p.trials_failed,
                        running=p.cases_running, note=note)

        return run_tune(manifest, space, out_dir, trials=trials, progress=on_progress, **kwargs)


def _print_result(result: Any, objective: str, out_dir: Path, quiet: bool) -> None:
    from tagloc_cli.batch.tune.outputs import summary_rows

    if not quiet:
        overall, per_log = summary_rows(result)
        n_pruned = sum(r.state == "pruned" for r in result.trials)
        t = Table(title=f"tagloc tune: {len(result.trials)} trials ({n_pruned} pruned) in {result.wall_s / 60:.1f} "
                  f"min; objective {objective}, {result.scoring.aggregate} over {len(result.seeds)} seeds; "
                  f"best chosen by {'worst log (--cv)' if result.selected_by == 'cv' else 'mean'}",
                  title_justify="left")
        for col in ("", "training", "cross-validated", "held out"):
            t.add_column(col, justify="left" if not col else "right")
        for row in overall:
            t.add_row(row["row"], _v(row["training"]), _v(row["cv"]), _v(row["held_out"]))
        out.print(t)
        t = Table(title="per log (diverged: the best's seeds above --diverged-m)", title_justify="left")
        ref = result.reference is not None
        cols = ["log", "", "defaults", "best", *(["reference"] if ref else []), "best/defaults",
                *(["best/reference"] if ref else []), "diverged"]
        for col in cols:
            t.add_column(col, justify="left" if col in ("log", "") else "right")
        for row in per_log:
            cells = [row["log"], row["role"], _v(row["defaults"]), _v(row["best"]),
                     *([_v(row["reference"])] if ref else []), _r(row["best_vs_defaults"]),
                     *([_r(row["best_vs_reference"])] if ref else []),
                     f"{row['best_diverged']}/{len(result.seeds)}"]
            t.add_row(*cells)
        out.print(t)
        for w in result.warnings:
            print_warning(w)
        for label, e in (("defaults", result.baseline), ("best", result.best.evaluation),
                         ("held out, defaults", result.holdout_baseline), ("held out, best", result.holdout_best)):
            if e is not None and e.error:
                print_warning(f"{label}: {e.error}")
        if result.importance:
            top = ", ".join(f"{k} {v:.2f}" for k, v in list(result.importance.items())[:5])
            err.print(f"importance: {top}", highlight=False)
    out.print(str(out_dir / "best_params.yaml"), highlight=False, soft_wrap=True)


def _r(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}x"


def register(app: typer.Typer) -> None:
    @app.command("tune")
    def tune(
        manifest: Annotated[Path, typer.Argument(help="Batch manifest: logs, parameter sets, seeds.")],
        space: Annotated[Path, typer.Option(
            "--space", help="Search space YAML: name: {low, high[, log, int, step]} or "
            "{choices: [...]}.")],
        out_dir: Annotated[Path, typer.Option("--out", help="Folder to write the results into.")],
        trials: Annotated[int, typer.Option("--trials", help="Number of trials.")] = 40,
        seeds: Annotated[int | None, typer.Option(
            "--seeds", help="Runs per log in each trial, seeds 0..N-1 (default: the manifest's seeds:, "
            "else 3).")] = None,
        aggregate: Annotated[str, typer.Option(
            "--aggregate", help="A log's figure over its seeds: mean (with the divergence penalty) or "
            "median.")] = "mean",
        diverged_m: Annotated[float, typer.Option(
            "--diverged-m", help="A run whose objective exceeds this (m) counts as diverged and costs "
            "2x this instead; 0 turns the penalty off.")] = 1.0,
        prune: Annotated[bool, typer.Option(
            "--prune/--no-prune", help="Stop a trial after a log where a seed diverged or it is worse "
            "than the median of the finished trials (Optuna's MedianPruner).")] = True,
        cv: Annotated[bool, typer.Option(
            "--cv", help="Leave-one-log-out: report the cross-validated error and choose the best by "
            "its worst log relative to the defaults.")] = False,
        objective: Annotated[str, typer.Option(
            "--objective", help="mean (position error), rmse, or weighted (mean + W * yaw "
            "mean).")] = "mean",
        yaw_weight: Annotated[float, typer.Option(
            "--yaw-weight", help="W of --objective weighted, metres per radian.")] = 1.0,
        holdout: Annotated[list[str] | None, typer.Option(
            "--holdout", help="A manifest log (path, name or glob) kept out of the search and "
            "replayed with the best parameters; repeat for more.")] = None,
        holdout_manifest: Annotated[Path | None, typer.Option(
            "--holdout-manifest", help="A manifest of held-out logs (none of them in MANIFEST), "
            "replayed with the defaults and the best parameters.")] = None,
        reference_errors: Annotated[Path | None, typer.Option(
            "--reference-errors", help="CSV log,error_m: a reference's error on each tuning and "
            "held-out log (e.g. nav2's), shown beside the results.")] = None,
        engine: Annotated[str, typer.Option("--engine", help="local or ray.")] = "local",
        jobs: Annotated[int | None, typer.Option(
            "--jobs", "-j", help="Cases at a time (default: the number of cores).")] = None,
        address: Annotated[str | None, typer.Option(
            "--address", help="Ray cluster address (default: a fresh local Ray instance).")] = None,
        case_timeout: Annotated[float | None, typer.Option(
            "--case-timeout", help="Seconds a case may run; past it the trial fails.")] = None,
        seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the TPE sampler.")] = 0,
        set_name: Annotated[str | None, typer.Option(
            "--set", help="Parameter set of the manifest to start from (default: the first).")] = None,
        parallel_trials: Annotated[int | None, typer.Option(
            "--parallel-trials", help="Trials asked at once (default: enough to fill the "
            "workers with one log's seeds). Same seed and value: same trials.")] = None,
        force: Annotated[bool, typer.Option(
            "--force", help="Overwrite the --out folder (and drop an interrupted search's journal).")] = False,
        resume: Annotated[bool, typer.Option(
            "--resume", help="Continue an interrupted search from OUT.journal.jsonl (same options); its "
            "trials are not run again.")] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress, no table.")] = False,
    ) -> None:
        """Tune AMCL / tag-fusion parameters over a manifest's logs with Optuna (TPE)."""
        options = {"objective": objective, "yaw_weight": yaw_weight, "aggregate": aggregate,
                   "diverged_m": diverged_m if diverged_m != 0 else None, "seeds": seeds,
                   "prune": prune, "cv": cv, "holdout": holdout or [], "holdout_manifest": holdout_manifest,
                   "reference_errors": reference_errors, "seed": seed, "set_name": set_name,
                   "parallel_trials": parallel_trials, "resume": resume}
        tune_command(manifest, space, trials, out_dir, options, engine, jobs, address, case_timeout,
                     force, quiet)
