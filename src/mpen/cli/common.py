"""What the commands share: the one-line failure, warnings and notes on stderr, progress of a long step,
number and column-list parsing, and the options of the data-file commands."""

from __future__ import annotations

import math
import sys
import time as clock
import typing
from pathlib import Path
from typing import Annotated

import typer


def fail(message: str) -> typing.NoReturn:
    """One line on stderr, exit code 2: how every command ends on bad input."""
    typer.echo(f"mpen: error: {message}", err=True)
    raise typer.Exit(2)


Opt = typer.Option


def column_list(value: str | None) -> tuple[str, ...] | None:
    """A comma-separated column list."""
    if value is None:
        return None
    return tuple(v.strip() for v in value.split(",") if v.strip())


def one_line(e: BaseException | str) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def warn(message: str) -> None:
    typer.echo(f"mpen: warning: {message}", err=True)


def warn_unnamed_failures(dataset) -> None:
    """A warning when the log's episodes look as if they end in failures that no column names."""
    from mpen.data.failures import unnamed_failures

    hint = unnamed_failures(dataset.transitions)
    if hint is not None:
        warn(hint)


def note(message: str) -> None:
    typer.echo(message, err=True)


def check_out_dir(out: Path, problem) -> None:
    """Refuse to replace a file, or a directory that is neither empty nor an mpen directory holding only its
    own files (``problem``: the format's check, asked again by the save right before its rename)."""
    why = problem(out)
    if why:
        raise ValueError(f"--out {out} {why}; not replacing it")


def parse_numbers(text: str, option: str) -> list[float]:
    """Comma-separated numbers of an option; ValueError naming the option otherwise."""
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"{option} expects comma-separated numbers, got {text!r}") from None


def parse_levels(text: str) -> list[float]:
    out = parse_numbers(text, "--action-levels")
    if not out or not all(math.isfinite(x) for x in out):
        raise ValueError(f"--action-levels expects comma-separated finite numbers, got {text!r}")
    return out


class Progress:
    """Progress of a long step on stderr: a rich bar on a terminal, else a plain line per 10 % of the total
    but at most one every ``MPEN_PROGRESS_SECONDS`` (default 10; the last line always), so a log file shows
    it as it happens."""

    def __init__(self, what: str, total: int, unit: str):
        from mpen.experiments.runner.progress import report_seconds

        self.what, self.total, self.unit = what, max(1, int(total)), unit
        self.start = self.last = clock.monotonic()
        self.every = report_seconds()
        self.tenth = 0
        self.bar = None
        if sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.bar = Progress(
                TextColumn(what),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TextColumn("{task.fields[info]}"),
                console=Console(stderr=True),
            )

    def __enter__(self) -> Progress:
        if self.bar is not None:
            self.bar.__enter__()
            self.task = self.bar.add_task(self.what, total=self.total, info="")
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.__exit__(*exc)

    def update(self, done: int, info: str = "") -> None:
        if self.bar is not None:
            self.bar.update(self.task, completed=done, info=info)
            return
        tenth = min(10, 10 * int(done) // self.total)
        now = clock.monotonic()
        if (tenth > self.tenth and now - self.last >= self.every) or done >= self.total:
            self.tenth, self.last = max(tenth, self.tenth), now
            extra = f", {info}" if info else ""
            note(
                f"mpen: {self.what}: {self.unit} {int(done):,} of {self.total:,} "
                f"({100 * int(done) // self.total} %){extra}, {clock.monotonic() - self.start:.0f} s"
            )


KNOWN_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError)


def run_body(body) -> None:
    """Run a command body; data, model and setting errors become one line on stderr and exit code 2."""
    try:
        body()
    except typer.Exit:
        raise
    except MemoryError:
        fail("out of memory; use a smaller data file or smaller settings")
    except KNOWN_ERRORS as e:  # DataError, ModelFileError, PolicyFileError, OutputError are ValueErrors
        fail(one_line(e))


def load_model_dir(path: Path):
    from mpen.models.checkpoint import load_model

    return load_model(path)


def column_overrides(obs, action, reward, episode, time, terminal, terminal_on_last) -> dict:
    """The column options of a command that reads a log with a model's or a policy's mapping (None: not
    given, the mapping's own), as ``columns_for_model`` and ``read_for_policy`` take them."""
    given = dict(obs=column_list(obs), action=column_list(action), reward=reward, episode=episode, time=time)
    return given | dict(terminal=terminal, terminal_on_last=terminal_on_last)


# size: the column options of every command that reads a log with a model, passed through as given
def read_with_model(
    data: Path, model, obs, action, reward, episode, time, terminal, terminal_on_last, say: bool = True
):
    """The table, the Dataset read with the model's column mapping (options override it) and the line that
    says which mapping (printed unless ``say`` is false)."""
    from mpen.data.io import read_table
    from mpen.pipeline import columns_for_model, read_for_model

    given = column_overrides(obs, action, reward, episode, time, terminal, terminal_on_last)
    cols = columns_for_model(model, **given)
    named = [f"--{k.replace('_', '-')}" for k, v in given.items() if v is not None]
    source = "the model's" + (f", with {' '.join(named)} from the command line" if named else "")
    df = read_table(data)
    dataset = read_for_model(df, model, name=str(data), **given)
    line = f"mpen: columns ({source}): {cols.describe()}"
    if say:
        note(line)
    return df, dataset, line


DataOpt = Annotated[Path, Opt("--data", help="CSV, Parquet or NPZ file (by extension)")]


OverwriteOpt = Annotated[
    bool, Opt("--overwrite", help="replace an existing output file (never an input; without it: refused)")
]


ModelOpt = Annotated[Path, Opt("--model", help="model directory written by `mpen fit`")]


EpisodeOpt = Annotated[str | None, Opt(help="episode id column (default: the whole file is one episode)")]


TimeOpt = Annotated[str | None, Opt(help="time column: must increase within each episode")]


TerminalOpt = Annotated[str | None, Opt(help="column marking failures (absorbing; true/false or 1/0)")]


ObsOverride = Annotated[str | None, Opt("--obs", help="observation columns (default: the model's)")]


ActionOverride = Annotated[str | None, Opt("--action", help="action column(s) (default: the model's)")]


RewardOverride = Annotated[str | None, Opt("--reward", help="reward column (default: the model's)")]


EpisodeOverride = Annotated[str | None, Opt("--episode", help="episode id column (default: the model's)")]


TimeOverride = Annotated[str | None, Opt("--time", help="time column (default: the model's)")]


TerminalOverride = Annotated[str | None, Opt("--terminal", help="failure column (default: the model's)")]


TerminalOnLastOverride = Annotated[
    bool | None,
    Opt(
        "--terminal-on-last/--no-terminal-on-last",
        help="a negative reward on a last row is a failure (default: as the model was fit)",
    ),
]


def setting_options(cls: type, names: typing.Sequence[str]) -> list:
    """Command-line options for the fields ``names`` of the settings dataclass ``cls``, from each field's
    metadata (:func:`mpen.dotted.documented`: its help, and for text its choices): ``--field-name`` flags
    (``--x/--no-x`` for booleans), each defaulting to None (not given), as :class:`inspect.Parameter`
    objects of a command's signature."""
    import dataclasses
    import inspect
    from enum import StrEnum

    from mpen.dotted import CHOICES, HELP

    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    out = []
    for name in names:
        meta, kind = fields[name].metadata, hints[name]
        flag = "--" + name.replace("_", "-")
        if CHOICES in meta:
            title = "".join(part.title() for part in name.split("_"))
            kind, decls = StrEnum(title, {c: c for c in meta[CHOICES]}), ()
        elif kind is bool:
            decls = (f"{flag}/--no-{flag[2:]}",)
        else:
            decls = ()
        annotation = Annotated[kind | None, Opt(*decls, help=meta[HELP])]
        keyword = inspect.Parameter.KEYWORD_ONLY
        out.append(inspect.Parameter(name, keyword, default=None, annotation=annotation))
    return out


def given_values(options: dict, names: typing.Sequence[str]) -> dict:
    """The values of the options ``names`` as the settings take them (a choice's text for an enum)."""
    from enum import Enum

    return {k: options[k].value if isinstance(options[k], Enum) else options[k] for k in names}
