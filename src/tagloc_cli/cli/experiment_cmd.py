"""``tagloc experiment``: the paper's four cases on the shipped corridor logs, as Table 1."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from tagloc_cli.cli.common import check_output_path, err, out, print_table, progress_lines, user_errors

if TYPE_CHECKING:
    from tagloc_cli.experiment import CaseResult


def experiment(
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for runs, experiment.json, table1.md "
                                          "and the report.")] = Path("experiment"),
    seeds: Annotated[int, typer.Option("--seeds", help="Seeds per case (0..N-1).")] = 10,
    jobs: Annotated[int, typer.Option("--jobs", help="Cases run in parallel processes.")] = (
        os.cpu_count() or 1),
    sample_dir: Annotated[Path, typer.Option("--sample-logs", help="Folder of the sample logs.")] = Path(
        "sample_logs"),
    maps_dir: Annotated[Path, typer.Option("--maps", help="Folder of the maps and tag maps.")] = Path("maps"),
    params_file: Annotated[Path | None, typer.Option("--params", help="Parameters YAML applied to every "
                                                     "case (plain or nav2 file).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress display.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing --out folder; run a "
                                        "sweep of more than --max-cases cases.")] = False,
    sweep: Annotated[list[str] | None, typer.Option(
        "--sweep", help="NAME=V1,V2,...: Table 1's techniques at each value of one degradation "
        "(repeatable; --list-sweeps names them).")] = None,
    sweep_file: Annotated[Path | None, typer.Option(
        "--sweep-file", help="YAML mapping NAME: [values] of the sweeps to run.")] = None,
    max_cases: Annotated[int, typer.Option("--max-cases", help="Refuse a sweep of more cases than "
                                           "this without --force.")] = 300,
    list_sweeps: Annotated[bool, typer.Option("--list-sweeps", help="List the degradations a "
                                              "sweep can vary, and exit.")] = False,
) -> None:
    """Run {amcl, fused (paper), hybrid} x {low-, high-range laser} x seeds and print Table 1, or
    with --sweep the same techniques against a degradation's size."""
    from tagloc_cli.experiment import run_experiment, table_markdown
    from tagloc_cli.params import load_params_file

    if list_sweeps:
        from tagloc_cli.experiment_sweep import known_sweeps

        for name, what in known_sweeps().items():
            out.print(f"{name}: {what}", highlight=False, markup=False, soft_wrap=True)
        return
    if sweep or sweep_file:
        _run_sweeps(sweep or [], sweep_file, out_dir, seeds, jobs, sample_dir, maps_dir, params_file,
                    quiet, force, max_cases)
        return
    with user_errors():
        check_output_path(out_dir, force, "experiment folder", folder=True,
                          inputs=(sample_dir, maps_dir, params_file))
        params = load_params_file(params_file) if params_file else {}
        if quiet:
            res = run_experiment(sample_dir, maps_dir, out_dir, seeds=seeds, jobs=jobs, params=params)
        elif progress_lines():
            res = run_experiment(sample_dir, maps_dir, out_dir, seeds=seeds, jobs=jobs, params=params,
                                 progress=_case_line)
        else:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            prog = Progress(TextColumn("[bold]experiment"), BarColumn(), MofNCompleteColumn(),
                            TextColumn("cases"), TimeElapsedColumn(), console=err, transient=True)
            with prog:
                task = prog.add_task("cases", total=6 * seeds)
                res = run_experiment(sample_dir, maps_dir, out_dir, seeds=seeds, jobs=jobs, params=params,
                                     progress=lambda done, total, _: prog.update(task, completed=done))
    table = Table(title=f"Table 1: corridor, mean ± std over {seeds} seeds (paper's numbers beside)")
    for col in ("Technique", "Laser range", "Pos. error (m)", "Yaw error (rad)", "RMSE (m)", "max (m)",
                "paper pos.", "paper yaw"):
        table.add_column(col, justify="left" if col in ("Technique", "Laser range") else "right")
    for r in res.table():
        table.add_row(r["technique"], r["laser_range"], f"{r['pos_mean_m']:.3f} ± {r['pos_std_m']:.3f}",
                      f"{r['yaw_mean_rad']:.3f} ± {r['yaw_std_rad']:.3f}", f"{r['rmse_m']:.3f}",
                      f"{r['max_m']:.3f}", _paper(r["paper_pos_m"], 2), _paper(r["paper_yaw_rad"], 3))
    print_table(table)
    for line in table_markdown(res).splitlines():
        if line.startswith("- gain"):
            out.print(line[2:], highlight=False)
    err.print(f"{len(res.cases)} cases in {res.wall_s:.1f} s with {jobs} job(s); written to {out_dir}",
              highlight=False)


def _run_sweeps(texts: list[str], sweep_file: Path | None, out_dir: Path, seeds: int, jobs: int,
                sample_dir: Path, maps_dir: Path, params_file: Path | None, quiet: bool, force: bool,
                max_cases: int) -> None:
    from tagloc_cli.experiment_sweep import load_sweep_file, parse_sweep, run_sweep
    from tagloc_cli.experiment_sweep_report import sweep_markdown
    from tagloc_cli.params import load_params_file

    with user_errors():
        sweeps = [parse_sweep(t) for t in texts]
        if sweep_file is not None:
            sweeps += load_sweep_file(sweep_file)
        check_output_path(out_dir, force, "experiment folder", folder=True,
                          inputs=(sample_dir, maps_dir, params_file))
        params = load_params_file(params_file) if params_file else {}

        def line(done: int, total: int, key: str) -> None:
            if not quiet:
                err.print(f"sweep: {done}/{total} {key}", markup=False, highlight=False)

        res = run_sweep(sweeps, sample_dir, maps_dir, out_dir, seeds=seeds, jobs=jobs, params=params,
                        max_cases=max_cases, force=force, progress=line)
    out.print(sweep_markdown(res), highlight=False, markup=False, soft_wrap=True)
    err.print(f"written to {out_dir} (sweep.md, sweep.json, figures/)", highlight=False)


def _case_line(done: int, total: int, c: CaseResult) -> None:
    """One stderr line per finished case (stderr is a log, not a terminal)."""
    err.print(f"experiment: {done}/{total} {c.case.name}: pos mean {c.pos_mean_m:.3f} m, yaw mean "
              f"{c.yaw_mean_rad:.3f} rad ({c.wall_s:.1f} s)", markup=False, highlight=False,
              soft_wrap=True)


def _paper(v: float, digits: int) -> str:
    return "-" if v != v else f"{v:.{digits}f}"  # NaN: the paper has no such row


def register(app: typer.Typer) -> None:
    app.command("experiment")(experiment)
