"""The root `mpen` command group: usage errors as one line with exit code 2, every integer option bounded,
--version, and the JAX platform check."""

from __future__ import annotations

import os
import sys
import typing
from typing import Annotated

import typer
from typer.core import TyperGroup

from mpen.cli.common import fail, one_line
from mpen.deploy.limits import MAX_INTEGER_OPTION, MAX_SEED

try:  # typer >= 0.2x carries its own copy of click
    from typer._click import exceptions as _usage
except ImportError:  # pragma: no cover
    import click.exceptions as _usage  # type: ignore[no-redef]


def _is_integer(param) -> bool:
    """Whether a command's parameter takes an integer (``int`` or ``int | None``)."""
    annotation = getattr(getattr(param, "type_descriptor", None), "annotation", None)
    return annotation is int or (
        int in typing.get_args(annotation) and bool not in typing.get_args(annotation)
    )


def _in_range(callback, low: int | None, high: int):
    """A parameter callback refusing an integer outside [low, high] (a usage error naming the option)."""

    def check(ctx, param, value):
        if value is not None and not ((low is None or value >= low) and value <= high):
            shown = f"{low:,} to {high:,}" if low is not None else f"at most {high:,}"
            raise _usage.BadParameter(f"{value:,} is out of range ({shown})", ctx=ctx, param=param)
        return value if callback is None else callback(ctx, param, value)

    check.bounded = True  # type: ignore[attr-defined]
    return check


def _bound_integers(group) -> None:
    """Every integer option of every command gets an upper bound (JAX counts in int32), and ``--seed`` the
    range [0, MAX_SEED]: a value outside is a usage error naming the option, before anything runs."""
    for command in group.commands.values():
        for param in command.params:
            if _is_integer(param) and not getattr(param.callback, "bounded", False):
                seed = param.name == "seed"
                param.callback = _in_range(
                    param.callback, 0 if seed else None, MAX_SEED if seed else MAX_INTEGER_OPTION
                )


class _OneLineErrors(TyperGroup):
    """Usage errors (unknown option, bad choice, not a number) as one line on stderr with exit code 2, like
    every other error of the command."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):  # type: ignore[override]
        _bound_integers(self)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except _usage.NoArgsIsHelpError:
            return super().main(args, prog_name, complete_var, standalone_mode, **extra)
        except _usage.UsageError as e:
            command = " ".join(["mpen", *e.ctx.command_path.split()[1:]]) if e.ctx is not None else "mpen"
            where = f" (see '{command} --help')"
            typer.echo(f"mpen: error: {one_line(e.format_message())}{where}", err=True)
            sys.exit(2)
        except _usage.ClickException as e:
            e.show()
            sys.exit(e.exit_code)
        except typer.Abort:
            typer.echo("Aborted!", err=True)
            sys.exit(1)
        if not standalone_mode:
            return rv
        sys.exit(rv if isinstance(rv, int) else 0)


app = typer.Typer(no_args_is_help=True, add_completion=False, help=__doc__, cls=_OneLineErrors)


def _version(value: bool) -> None:
    if value:
        from mpen import __version__

        typer.echo(f"mpen {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="print the version and exit")
    ] = False,
) -> None:
    """Markov Decision Process Extraction Networks: data-efficient RL on partially observable plants."""
    from mpen import compile_cache

    _check_platforms()
    compile_cache.enable()  # compiled programs are kept for the next task and run (MPEN_JAX_CACHE=off: not)


def _check_platforms() -> None:
    """With ``JAX_PLATFORMS`` naming anything but cpu, start JAX now: a platform this machine lacks is one
    line saying which was asked for and which are there (JAX itself fails later with a bare AssertionError
    or RuntimeError deep in a command)."""
    value = os.environ.get("JAX_PLATFORMS", "")
    asked = [p.strip() for p in value.split(",") if p.strip()]
    if not asked or asked == ["cpu"]:
        return
    try:
        import jax

        jax.devices()
    except Exception:  # JAX raises RuntimeError, AssertionError, ... for a missing backend
        fail(
            f"JAX_PLATFORMS={value} asks for {', '.join(asked)}, but this machine's JAX has "
            f"{_available_platforms()}; unset JAX_PLATFORMS or name one of those"
        )


def _available_platforms() -> str:
    """The platforms JAX finds without ``JAX_PLATFORMS`` (in a fresh process: JAX cannot start twice)."""
    import subprocess

    env = {k: v for k, v in os.environ.items() if k != "JAX_PLATFORMS"}
    code = "import jax; print(','.join(sorted({d.platform for d in jax.devices()})))"
    try:
        done = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return "no platform it can start"
    return f"only {done.stdout.strip() or 'none'}"
