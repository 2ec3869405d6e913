"""The `mpen` command."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(no_args_is_help=True, add_completion=False, help=__doc__)


def fail(message: str) -> None:
    """One line on stderr, exit code 2."""
    typer.echo(f"mpen: error: {message}", err=True)
    raise typer.Exit(2)


@app.callback()
def main() -> None:
    """Markov Decision Process Extraction Networks: data-efficient RL on partially observable plants."""


@app.command()
def reproduce(
    out: Annotated[Path, typer.Option(help="output directory")] = Path("runs/reproduce"),
    conditions: Annotated[
        str, typer.Option(help="comma-separated: full, observed, mpen")
    ] = "full,observed,mpen",
    trials: Annotated[int | None, typer.Option(help="trials per condition (paper: 25)")] = None,
    seed: Annotated[int, typer.Option(help="trial i uses seed + i")] = 0,
    quick: Annotated[bool, typer.Option("--quick", help="reduced but honest run in a few minutes")] = False,
    budget: Annotated[int | None, typer.Option(help="online transitions per trial")] = None,
    eval_runs: Annotated[int | None, typer.Option(help="greedy evaluation runs per curve point")] = None,
    cache: Annotated[
        Path | None, typer.Option(help="keep trained MPENs here and reuse them (same settings and seed)")
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="override any setting, e.g. --set table.gamma=0.99 (repeatable)"),
    ] = None,
) -> None:
    """The paper's experiment (Fig. 2): policy iteration on the full state, raw observation, MPEN state."""
    from mpen.experiments.config import ExperimentConfig, override
    from mpen.experiments.config import quick as make_quick

    cfg = ExperimentConfig()
    if quick:
        cfg = make_quick(cfg)
    try:
        cfg = override(cfg, "conditions", conditions)
        cfg = override(cfg, "seed", str(seed))
        if trials is not None:
            cfg = override(cfg, "trials", str(trials))
        if budget is not None:
            cfg = override(cfg, "protocol.budget", str(budget))
        if eval_runs is not None:
            cfg = override(cfg, "protocol.eval_runs", str(eval_runs))
        for item in set_ or []:
            key, eq, value = item.partition("=")
            if not eq:
                raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
            cfg = override(cfg, key.strip(), value.strip())
        from mpen.experiments.conditions import CONDITIONS

        bad = [c for c in cfg.conditions if c not in CONDITIONS]
        if not cfg.conditions:
            raise ValueError(f"--conditions is empty; choose from {', '.join(CONDITIONS)}")
        if bad:
            raise ValueError(f"unknown condition(s) {', '.join(bad)}; choose from {', '.join(CONDITIONS)}")
        if cfg.trials < 1:
            raise ValueError("--trials must be at least 1")
    except ValueError as e:
        fail(str(e))
    from mpen.experiments.reproduce import run

    run(cfg, out, cache_dir=cache)
    typer.echo(f"results in {out}/ (results.json, curves.csv, summary.json, figure.png)", err=True)


if __name__ == "__main__":
    app()
