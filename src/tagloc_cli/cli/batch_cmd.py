"""``tagloc batch MANIFEST.yaml --out RESULTS_DIR``: many replays (log x parameter set x seed).

Each case is replay + evaluate in its own worker process: a local pool (``--jobs N``, default
the number of cores) or Ray (``--engine ray``; ``--address`` joins a cluster, whose nodes must
see the logs and maps at the same paths: see :mod:`tagloc_cli.batch`). Running the same command
again skips finished cases. Exit code 0 when every case is ok, 1 when some failed (the batch
still finishes and lists them), 2 for bad input (the manifest, the engine options).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.table import Table

from tagloc_cli.cli.common import err, out, print_error, print_table, print_warning, progress_lines, user_errors

if TYPE_CHECKING:
    from rich.progress import Progress

    from tagloc_cli.batch.run import BatchResult


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{float(v):.{digits}f}"


def summary_table(summary: list[dict[str, Any]], title: str) -> Table:
    """Parameter sets ranked by mean position error, mean ± std over logs and seeds."""
    t = Table(title=title, title_justify="left")
    for col, just in (("rank", "right"), ("params", "left"), ("mode", "left"), ("ok", "right"),
                      ("pos mean (m)", "right"), ("pos RMSE (m)", "right"),
                      ("yaw mean (rad)", "right"), ("wall (s)", "right")):
        t.add_column(col, justify=just)  # type: ignore[arg-type]
    order = sorted(summary, key=lambda s: (s["rank"] is None, s["rank"] or 0, s["params"]))

    def pm(s: dict[str, Any], key: str, digits: int = 3) -> str:
        m, sd = s[f"{key}_mean"], s[f"{key}_std"]
        if m is None:
            return "-"
        return f"{m:.{digits}f} ± {sd:.{digits}f}"

    for s in order:
        t.add_row(str(s["rank"] or "-"), s["params"], str(s["mode"] or "-"),
                  f"{s['n_ok']}/{s['n_cases']}", pm(s, "pos_mean"), pm(s, "pos_rmse"),
                  pm(s, "yaw_mean"), _fmt(s["wall_s_mean"], 1))
    return t


def progress_display(label: str) -> Progress:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[failed]} failed"), TextColumn("{task.fields[running]} running"),
        TextColumn("{task.fields[note]}"),
        TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
        console=err, transient=True)


def _line_progress() -> Callable[[Any], None]:
    """One stderr line per finished case (stderr is a log, not a terminal)."""
    seen = {"done": 0}

    def on_progress(p: Any) -> None:
        if p.done > seen["done"]:
            seen["done"] = p.done
            failed = f", {p.failed} failed" if p.failed else ""
            err.print(f"batch: {p.done}/{p.total} cases done{failed} ({p.elapsed_s:.0f} s)",
                      markup=False, highlight=False, soft_wrap=True)

    return on_progress


def batch_command(manifest_path: Path, out_dir: Path, jobs: int | None, engine: str,
                  address: str | None, case_timeout: float | None, force: bool,
                  quiet: bool) -> None:
    from tagloc_cli.batch.run import BatchInterrupted

    try:
        result = _run(manifest_path, out_dir, spec_options=(jobs, engine, address, case_timeout),
                      force=force, quiet=quiet)
    except BatchInterrupted as exc:
        sys.stderr.write(f"tagloc: interrupted: {exc.done} of {exc.total} cases done; run the same "
                         "command to resume\n")
        raise typer.Exit(code=130) from None
    if result.failed:
        for r in result.failed:
            print_error(f"case {r['case']} failed: {r['error']}")
        print_error(f"{len(result.failed)} of {len(result.rows)} cases failed; see "
                    f"{out_dir / 'results.csv'} and each case's metrics.json")
        raise typer.Exit(code=1)


def _run(manifest_path: Path, out_dir: Path, spec_options: tuple[int | None, str, str | None,
         float | None], force: bool, quiet: bool) -> BatchResult:
    from tagloc_cli.batch.engines.spec import EngineSpec
    from tagloc_cli.batch.manifest import load_manifest
    from tagloc_cli.batch.run import BatchProgress, check_out_dir, run_batch

    jobs, engine, address, case_timeout = spec_options
    with user_errors():
        spec = EngineSpec(engine=engine, jobs=jobs, timeout_s=case_timeout, address=address)
        spec.check()
        manifest = load_manifest(manifest_path)
        check_out_dir(out_dir)  # before the progress display starts
        from tagloc_cli.batch.cases import tag_map_warnings

        for w in tag_map_warnings(manifest.logs, list(manifest.sets.values())):
            print_warning(w)
        if quiet:
            result = run_batch(manifest, out_dir, spec, force=force)
        elif progress_lines():
            result = run_batch(manifest, out_dir, spec, force=force, progress=_line_progress())
        else:
            prog = progress_display("batch")
            with prog:
                task = prog.add_task("batch", total=None, failed=0, running=0, note="")

                def on_progress(p: BatchProgress) -> None:
                    note = f"{p.skipped} already done" if p.skipped else ""
                    prog.update(task, total=p.total, completed=p.done, failed=p.failed,
                                running=p.running, note=note)

                result = run_batch(manifest, out_dir, spec, force=force, progress=on_progress)
        if not quiet:
            print_table(summary_table(result.summary, f"{len(result.rows)} cases, "
                                    f"{result.ran} run, {result.skipped} already done "
                                    f"({result.wall_s:.1f} s, {result.engine})"))
        if result.low_match:
            from tagloc_cli.batch.cases import low_match_warning

            print_warning(low_match_warning(result.low_match))
        out.print(str(out_dir / "results.csv"), highlight=False, soft_wrap=True)
    return result


def register(app: typer.Typer) -> None:
    @app.command("batch")
    def batch(
        manifest: Annotated[Path, typer.Argument(
            help="Manifest YAML: logs (with maps), named parameter sets, seeds.")],
        out_dir: Annotated[Path, typer.Option(
            "--out", help="Results folder (created; reused to resume).")],
        jobs: Annotated[int | None, typer.Option(
            "--jobs", "-j", help="Cases at a time (default: the number of cores; with "
            "--address: the cluster's CPUs).")] = None,
        engine: Annotated[str, typer.Option(
            "--engine", help="local (process pool) or ray.")] = "local",
        address: Annotated[str | None, typer.Option(
            "--address", help="Ray cluster address (HOST:PORT, ray://HOST:PORT or auto); "
            "default: a local Ray instance.")] = None,
        case_timeout: Annotated[float | None, typer.Option(
            "--case-timeout", help="Seconds a case may run before it is stopped and recorded "
            "as failed.")] = None,
        force: Annotated[bool, typer.Option(
            "--force", help="Run every case again, finished or not.")] = False,
        quiet: Annotated[bool, typer.Option(
            "--quiet", "-q", help="No progress display, no summary table.")] = False,
    ) -> None:
        """Replay and evaluate every log x parameter set x seed of a manifest, in parallel."""
        batch_command(manifest, out_dir, jobs, engine, address, case_timeout, force, quiet)
