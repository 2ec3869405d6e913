"""How every `mpen` command ends on bad input: one line on stderr and exit code 2 (shared by the command
modules, :mod:`mpen.cli` and :mod:`mpen.cli_claims`)."""

from __future__ import annotations

import typer


def fail(message: str) -> None:
    """One line on stderr, exit code 2."""
    typer.echo(f"mpen: error: {message}", err=True)
    raise typer.Exit(2)
