"""``early report``: tables and figures for any set of run directories."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from early.cli.shared import comma_list, command_line, console, fail


def report(
    run_dirs: Annotated[
        list[Path],
        typer.Argument(help="Run directories, or folders holding run directories (runs/)."),
    ],
    out: Annotated[Path, typer.Option(help="Where report.md, summary.csv, figures/ go.")] = Path(
        "report"
    ),
    title: Annotated[str, typer.Option(help="The report's heading.")] = "EARLY: results",
    methods: Annotated[
        str, typer.Option(help="Order of methods in tables and figures, comma-separated.")
    ] = "",
) -> None:
    """Tables and figures (the paper's Figures 3 and 5, steps-to-converge) for any runs."""
    from early.report import ReportConfig, write_report

    paths: list[Path] = []
    for path in run_dirs:
        if not path.is_dir():
            fail(f"RUN_DIR {path} is not a directory")
        if (path / "config.json").is_file():
            paths.append(path)
            continue
        # A folder of runs, such as an experiment's runs/.
        found = sorted(p for p in path.iterdir() if (p / "config.json").is_file())
        if not found:
            fail(
                f"RUN_DIR {path} is not a run directory (no config.json) and holds none; "
                "give run directories or folders of them, such as an experiment's runs/"
            )
        paths.extend(found)
    command = command_line()
    config = ReportConfig(out=out, title=title, methods=comma_list(methods), command=command)
    try:
        files = write_report(paths, config)
    except ValueError as error:
        fail(str(error))
    for warning in files.warnings:
        console.print(f"[yellow]skipped:[/yellow] {warning}", soft_wrap=True)
    console.print(f"report: [bold]{files.report}[/bold], {len(files.figures)} figures")
