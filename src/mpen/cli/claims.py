"""`mpen claims`: list, run and check the pre-registered claims of a claims file (mpen.preregistered)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from mpen.cli.common import fail

claims_app = typer.Typer(
    no_args_is_help=True,
    help="pre-registered claims: each runs once, on a seed block no setting was chosen on",
)
FILE = typer.Option("--file", help="the claims file; results go to results/ beside it")
DEFAULT_FILE = Path("claims/claims.toml")


def _load(path: Path):
    from mpen.preregistered import ClaimsError, load_claims

    try:
        return load_claims(path)
    except ClaimsError as e:
        fail(str(e))


@claims_app.command("list")
def list_claims(file: Annotated[Path, FILE] = DEFAULT_FILE) -> None:
    """Every claim: its seed block, its status (registered, running, holds, fails) and what it says."""
    from mpen.preregistered import status

    claims = _load(file)
    for c in claims.claims.values():
        typer.echo(f"{c.name}\tseeds {c.first_seed}-{c.last_seed}\t{status(claims, c.name)}\t{c.says}")


@claims_app.command("run")
def run(
    name: Annotated[str, typer.Argument(help="the claim to run")],
    file: Annotated[Path, FILE] = DEFAULT_FILE,
    workers: Annotated[
        int | None, typer.Option(help="passed to mpen reproduce (where it runs, not what); not for a study's")
    ] = None,
) -> None:
    """Run a claim once at the checkout's commit (no uncommitted changes) and store its result; an
    interrupted run resumes where it stopped; a claim with a stored result is refused (its block is spent)."""
    from mpen.preregistered import ClaimsError, run_claim
    from mpen.provenance import provenance

    claims = _load(file)
    extra = [] if workers is None else ["--workers", str(workers)]
    try:
        doc = run_claim(claims, name, extra, provenance=lambda: provenance(jax=False))
    except ClaimsError as e:
        fail(str(e))
    for c in doc["checks"]:
        typer.echo(_shown(c))
    typer.echo(f"claim {name} {'holds' if doc['holds'] else 'fails'}; result in {claims.result_path(name)}")


def _shown(c: dict) -> str:
    """One check's line: what was measured, its bound, and whether it holds."""
    sign, limit = (">=", c["at_least"]) if "at_least" in c else ("<=", c["at_most"])
    bound = f"{sign} {limit} ({_short(c['bound_value'])})" if isinstance(limit, str) else f"{sign} {limit:g}"
    verdict = "holds" if c["holds"] else "fails"
    if "condition" not in c:  # a study's check on its result file
        return f"{c['value']}: {_short(c['got'])} {bound}: {verdict}"
    within = f" (within {c['within']:,})" if "within" in c else ""
    return f"{c['condition']} {c['metric']}{within}: {c['value']} {bound}: {verdict}"


def _short(value) -> str:
    """A value of a check as a line shows it (a list by its length and its ends)."""
    if isinstance(value, list) and len(value) > 4:
        return f"[{value[0]}, {value[1]}, ..., {value[-1]}] ({len(value)} values)"
    return str(value)


@claims_app.command("check")
def check(file: Annotated[Path, FILE] = DEFAULT_FILE) -> None:
    """Check the file (no seed block used twice or spent) and every stored result against its claim and
    its run's files; exit 1 with one line per problem."""
    from mpen.preregistered import check_file

    claims = _load(file)
    problems = check_file(claims)
    for p in problems:
        typer.echo(p, err=True)
    if problems:
        raise typer.Exit(1)
    typer.echo(f"{len(claims.claims)} claims in {file}; every stored result matches its claim")
