"""The command reference (``docs/cli.md``), generated from the commands themselves, so that it says what
``mpen COMMAND --help`` says:

    python -m mpen.cli.reference > docs/cli.md

A test regenerates it and compares it with the committed page.
"""

from __future__ import annotations

import sys

import typer
from typer._click.core import Context

from mpen.cli import app

HEADER = """# Command reference

Every `mpen` command with its options, generated from the commands (`python -m mpen.cli.reference >
docs/cli.md`; a test keeps it current). `mpen COMMAND --help` says the same; how the commands fit
together is in [your own data](your-own-data.md) and [the paper's experiment](paper-reproduction.md).
"""


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _command(cmd, ctx: Context, path: list[str]) -> list[str]:
    lines = [f"## `{' '.join(path)}`", ""]
    for paragraph in (cmd.help or "").strip().split("\n\n"):
        if paragraph.strip():
            lines += [" ".join(paragraph.split()), ""]
    rows = [p.get_help_record(ctx) for p in cmd.params if not getattr(p, "hidden", False)]
    rows = [r for r in rows if r is not None and not r[0].startswith("--help")]
    if rows:
        lines += ["| option | what |", "|---|---|"]
        lines += [f"| `{_cell(decl)}` | {_cell(what)} |" for decl, what in rows]
        lines.append("")
    return lines


def reference() -> str:
    """The page: every command, and every subcommand of a command group, in the order `mpen --help` lists
    them."""
    group = typer.main.get_command(app)
    root = Context(group, info_name="mpen")
    lines = [HEADER]
    for name, cmd in group.commands.items():
        ctx = Context(cmd, info_name=name, parent=root)
        lines += _command(cmd, ctx, ["mpen", name])
        for sub_name, sub in getattr(cmd, "commands", {}).items():
            lines += _command(sub, Context(sub, info_name=sub_name, parent=ctx), ["mpen", name, sub_name])
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":
    sys.stdout.write(reference())
