"""`mpen reproduce` and `mpen config`: the paper's experiment and its settings, with the checks of a run's
configuration and memory."""

from __future__ import annotations

import math
import os
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from mpen.cli.common import fail
from mpen.deploy.limits import MAX_SEED, check_memory
from mpen.experiments import conditions as registry


class Executor(StrEnum):
    local = "local"
    ray = "ray"


# size: typer reads the command's options from this signature (one parameter per option)
def reproduce(
    out: Annotated[Path, typer.Option(help="output directory")] = Path("runs/reproduce"),
    conditions: Annotated[
        str | None,
        typer.Option(
            help=registry.help_text() + " (default: the preset's: "
            f"{','.join(registry.PAPER_CONDITIONS)} for paper and recommended; `mpen config` lists all "
            "settings)"
        ),
    ] = None,
    trials: Annotated[int | None, typer.Option(help="trials per condition (paper: 25)")] = None,
    seed: Annotated[int, typer.Option(help="trial i uses seed + i")] = 0,
    preset: Annotated[
        str,
        typer.Option(
            help="named settings applied first: paper (the paper's, the default), recommended (the best "
            "measured; studies/closed_loop/README.md) or efficient (the data-efficient pipeline mpen-lqr "
            "beside its comparisons; studies/data_efficiency/README.md); --quick, the options and --set "
            "then change what they name"
        ),
    ] = "paper",
    quick: Annotated[
        bool,
        typer.Option(
            "--quick",
            help="reduced but honest run: 5 trials, 10,000 transitions each, 10 evaluation runs per point, "
            "MPEN training capped at 60 epochs; with --preset efficient its own: mpen-lqr, full-lqr and "
            "observed, 3 trials to 3,000 transitions in all, training capped at 60 epochs (about 2 minutes)",
        ),
    ] = False,
    budget: Annotated[int | None, typer.Option(help="online transitions per trial")] = None,
    eval_runs: Annotated[int | None, typer.Option(help="greedy evaluation runs per curve point")] = None,
    distractors: Annotated[
        int | None, typer.Option(help="irrelevant observables after the partial view (protocol.distractors)")
    ] = None,
    cache: Annotated[
        Path | None, typer.Option(help="keep trained MPENs here and reuse them (same settings and seed)")
    ] = None,
    workers: Annotated[
        int,
        typer.Option(
            help="tasks in parallel: local processes, or CPUs of a local Ray (default: one per CPU core; "
            "1 = in this process; results do not change)"
        ),
    ] = 0,
    executor: Annotated[
        Executor, typer.Option(help="local (processes) or ray (needs mpen[ray])")
    ] = Executor.local,
    ray_address: Annotated[
        str | None, typer.Option(help="with --executor ray: an existing cluster (default: start a local one)")
    ] = None,
    chunk: Annotated[
        int, typer.Option(help="trials per task, stepped as one vmapped batch (part of the run's identity)")
    ] = 5,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="discard a previous run in --out with other settings")
    ] = False,
    quiet: Annotated[
        bool,
        typer.Option(
            "--quiet",
            help="no progress while the tasks run (else a bar on a terminal, or a line at least once a "
            "minute when stderr is a file or a pipe)",
        ),
    ] = False,
    grid: Annotated[
        list[str] | None,
        typer.Option(help="sweep: KEY=V1,V2 (repeatable; the grid's product, one run per point under --out)"),
    ] = None,
    sweep: Annotated[
        Path | None, typer.Option(help="sweep file (.toml or .json): [grid] KEY = [values], optional [set]")
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="override any setting, e.g. --set table.gamma=0.99 (repeatable); CONDITION:KEY=VALUE sets "
            "it for one condition only, e.g. --set mpen-nfq:nfq.gamma=0.95",
        ),
    ] = None,
) -> None:
    """The paper's experiment (Fig. 2): policy iteration on the full state, raw observation, MPEN state."""
    from mpen.dotted import key_values
    from mpen.experiments.config import ExperimentConfig, override
    from mpen.experiments.presets import apply_preset
    from mpen.experiments.presets import quick as make_quick

    try:
        cfg = apply_preset(ExperimentConfig(), preset)
    except ValueError as e:
        fail(str(e))
    if quick:
        cfg = make_quick(cfg)
    try:
        if conditions is not None:
            cfg = override(cfg, "conditions", conditions)
        cfg = override(cfg, "seed", str(seed))
        if trials is not None:
            cfg = override(cfg, "trials", str(trials))
        if budget is not None:
            cfg = override(cfg, "protocol.budget", str(budget))
        if distractors is not None:
            cfg = override(cfg, "protocol.distractors", str(distractors))
        if eval_runs is not None:
            cfg = override(cfg, "protocol.eval_runs", str(eval_runs))
        for key, value in key_values(set_ or []):
            cfg = override(cfg, key, value)
        from mpen.experiments import runner

        points = None
        check = _run_checker(workers, chunk)
        if grid or sweep:
            axes = runner.parse_grid(grid or [])
            if sweep is not None:
                from mpen.deploy.files import check_input_file
                from mpen.deploy.limits import MAX_SWEEP_BYTES

                check_input_file(sweep, "sweep file", ValueError, MAX_SWEEP_BYTES)
                file_grid, file_set = runner.load_sweep(sweep)
                for key, value in file_set.items():
                    cfg = override(cfg, key, value)
                both = set(axes) & set(file_grid)
                if both:
                    raise ValueError(f"{', '.join(sorted(both))} in both --grid and the sweep file")
                axes = {**file_grid, **axes}
            _check_grid_size(axes)
            points = runner.sweep_configs(cfg, axes, check)
        check(cfg)
        if executor.value not in runner.EXECUTORS:
            raise ValueError(
                f"--executor must be one of {', '.join(runner.EXECUTORS)}, got {executor.value!r}"
            )
        if chunk < 1 or workers < 0:
            raise ValueError("--chunk must be at least 1 and --workers at least 0")
        from mpen.deploy.files import check_writable

        check_writable(out)
        if cache is not None:
            check_writable(cache, "--cache")
    except ValueError as e:
        fail(str(e))
    options = dict(
        cache_dir=cache,
        executor=executor.value,
        workers=workers or os.cpu_count() or 1,
        ray_address=ray_address,
        chunk=chunk,
        overwrite=overwrite,
        quiet=quiet,
    )
    try:
        if points is not None:
            rows = runner.sweep(cfg, axes, out, check=check, **options)
            typer.echo(runner.sweep_table(rows, list(axes))[1], nl=False)
            typer.echo(
                f"sweep of {len(points)} runs in {out}/ (sweep.csv, sweep.md, one folder per run)", err=True
            )
            return
        runner.run(cfg, out, **options)
    except runner.RunDirError as e:  # also a damaged file of a run being resumed (RunDir.load)
        fail(str(e))
    typer.echo(
        f"results in {out}/ (results.json, curves.csv, summary.json, figure.png; state_r2.png: what the "
        "networks' states know)",
        err=True,
    )


def config_keys() -> None:
    """Every `--set` key of `mpen reproduce` (and `--grid`) with its type and default, and the conditions."""
    from mpen.experiments.conditions import CONDITIONS, PAPER_CONDITIONS
    from mpen.experiments.config import ExperimentConfig, setting_keys

    rows = setting_keys(ExperimentConfig())
    width = max(len(k) for k, _, _ in rows)
    for key, kind, default in rows:
        typer.echo(f"{key:<{width}}  {kind:<5}  {default}")
    from mpen.experiments.presets import PRESETS

    for name, sets in PRESETS.items():  # mpen reproduce --preset NAME
        shown = " ".join(f"{k}={v}" for k, v in sets.items()) or "(the defaults above)"
        typer.echo(f"--preset {name}: {shown}")
    typer.echo(f"conditions: {', '.join(CONDITIONS)} (default: {','.join(PAPER_CONDITIONS)})")


def _check_grid_size(axes: dict) -> None:
    """A sweep's grid (the product of its axes' lengths) of at most MAX_SWEEP_POINTS runs, checked before
    any point's configuration is built."""
    from mpen.deploy.limits import MAX_SWEEP_POINTS

    points = math.prod(len(v) for v in axes.values())
    if points > MAX_SWEEP_POINTS:
        sizes = " x ".join(f"{len(v):,}" for v in axes.values())
        raise ValueError(
            f"the sweep's grid has {points:,} points ({sizes}); the limit is {MAX_SWEEP_POINTS:,} runs "
            "(use fewer --grid values, or several sweeps)"
        )


def _run_checker(workers: int, chunk: int):
    """The check of one run's configuration (also every sweep point's): :func:`check_run_config`, then
    the trial count and seed range, and one task's memory against the limit."""

    def check(cfg) -> None:
        from mpen.deploy.limits import MAX_TRIALS

        check_run_config(cfg)
        if cfg.trials > MAX_TRIALS:
            raise ValueError(f"--trials must be at most {MAX_TRIALS:,}, got {cfg.trials:,}")
        if cfg.seed < 0 or cfg.seed + cfg.trials - 1 > MAX_SEED:
            raise ValueError(f"--seed and --seed + --trials - 1 must be in [0, {MAX_SEED:,}]")
        trials = min(chunk, cfg.trials)
        check_memory(
            trials * _trial_memory(cfg),
            f"one task ({trials} trials stepped together, {cfg.protocol.budget:,} transitions each)",
            "use a smaller --chunk, --budget, --eval-runs or mpen.transitions",
        )

    return check


def _trial_memory(cfg) -> int:
    """Estimated peak bytes of one trial of a run: the MPEN's training on the larger of its random
    transitions and the online budget (conditions with an MPEN), the Q ensembles on the budget, the
    transitions kept, and the evaluation runs' recall windows."""
    import dataclasses

    from mpen.pipeline import training_memory

    p = cfg.protocol
    obs = 4 + p.distractors
    rows = max(p.budget, cfg.mpen.transitions)
    need = 8 * 4 * rows * (obs + 8) + 8 * 4 * p.eval_runs * (cfg.mpen.network.past + 1) * (obs + 4)
    if any(c.startswith("mpen") for c in cfg.conditions):
        net = dataclasses.replace(cfg.mpen.network, obs_dim=max(cfg.mpen.network.obs_dim, obs))
        need += training_memory(net, cfg.mpen.training, rows)
    units = sum(cfg.nfq.hidden) + 3
    return need + cfg.nfq.ensemble * 4 * 4 * p.budget * units


def check_run_config(cfg) -> None:
    """Conditions known and not empty, at least one trial (ValueError with a one-line message)."""
    CONDITIONS = registry.CONDITIONS
    bad = [c for c in cfg.conditions if c not in CONDITIONS]
    if not cfg.conditions:
        raise ValueError(f"--conditions is empty; choose from {', '.join(CONDITIONS)}")
    if bad:
        raise ValueError(f"unknown condition(s) {', '.join(bad)}; choose from {', '.join(CONDITIONS)}")
    if cfg.trials < 1:
        raise ValueError("--trials must be at least 1")
    registry.check_settings(cfg)  # a planner's setting refused where it would be silently without effect
