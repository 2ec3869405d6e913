"""The `mpen` command."""

from __future__ import annotations

import json
import math
import os
import sys
import time as clock
import typing
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer
from typer.core import TyperGroup

from mpen import planners
from mpen.cli_fail import fail
from mpen.experiments import conditions as registry
from mpen.presets import PRESETS, presets_help

try:  # typer >= 0.2x carries its own copy of click
    from typer._click import exceptions as _usage
except ImportError:  # pragma: no cover
    import click.exceptions as _usage  # type: ignore[no-redef]

from mpen.deploy.limits import MAX_FIT_HORIZON, MAX_INTEGER_OPTION, MAX_SEED, check_memory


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
            typer.echo(f"mpen: error: {_one_line(e.format_message())}{where}", err=True)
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


class Executor(StrEnum):
    local = "local"
    ray = "ray"


# plan --method: the planner table's choices (a grid rule of the table planner, nfq, rcnn)
Method = StrEnum("Method", {m: m for m in planners.cli_methods()})


class ActionType(StrEnum):
    auto = "auto"
    discrete = "discrete"
    continuous = "continuous"


class Connector(StrEnum):
    linear = "linear"
    mlp = "mlp"


PresetName = StrEnum("PresetName", {n: n for n in PRESETS})


class LRSchedule(StrEnum):
    constant = "constant"
    cosine = "cosine"


class ValSplit(StrEnum):
    shared = "shared"
    folds = "folds"


class Split(StrEnum):
    auto = "auto"
    validation = "validation"
    train = "train"
    all = "all"


class View(StrEnum):
    partial = "partial"
    full = "full"


@app.command()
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
        for item in set_ or []:
            key, eq, value = item.partition("=")
            if not eq:
                raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
            cfg = override(cfg, key.strip(), value.strip())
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


@app.command("config")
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
    """The check of one run's configuration (also every sweep point's): :func:`_check_run_config`, then
    the trial count and seed range, and one task's memory against the limit."""

    def check(cfg) -> None:
        from mpen.deploy.limits import MAX_TRIALS

        _check_run_config(cfg)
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


def _check_run_config(cfg) -> None:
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


# --------------------------------------------------------------------------------------------------------
# Your own data: fit, evaluate, encode, plan (and simulate a cart-pole or Industrial Benchmark log)

Opt = typer.Option


def _names(value: str | None) -> tuple[str, ...] | None:
    """A comma-separated column list."""
    if value is None:
        return None
    return tuple(v.strip() for v in value.split(",") if v.strip())


def _one_line(e: BaseException | str) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _warn(message: str) -> None:
    typer.echo(f"mpen: warning: {message}", err=True)


def _warn_unnamed_failures(dataset) -> None:
    """A warning when the log's episodes look as if they end in failures that no column names."""
    from mpen.data.failures import unnamed_failures

    hint = unnamed_failures(dataset.transitions)
    if hint is not None:
        _warn(hint)


def _info(message: str) -> None:
    typer.echo(message, err=True)


def _with_given(defaults, settings: dict):
    """``defaults`` (a dataclass) with every option the user gave (not None) in ``settings`` set."""
    import dataclasses

    return dataclasses.replace(defaults, **{k: v for k, v in settings.items() if v is not None})


def _check_out_dir(out: Path, problem) -> None:
    """Refuse to replace a file, or a directory that is neither empty nor an mpen directory holding only its
    own files (``problem``: the format's check, asked again by the save right before its rename)."""
    why = problem(out)
    if why:
        raise ValueError(f"--out {out} {why}; not replacing it")


def _numbers(text: str, option: str) -> list[float]:
    """Comma-separated numbers of an option; ValueError naming the option otherwise."""
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"{option} expects comma-separated numbers, got {text!r}") from None


def _levels(text: str) -> list[float]:
    out = _numbers(text, "--action-levels")
    if not out or not all(math.isfinite(x) for x in out):
        raise ValueError(f"--action-levels expects comma-separated finite numbers, got {text!r}")
    return out


def _at_least(name: str, value, low) -> None:
    if value is not None and not value >= low:
        raise ValueError(f"{name} must be at least {low}, got {value}")


class _Progress:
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

    def __enter__(self) -> _Progress:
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
            _info(
                f"mpen: {self.what}: {self.unit} {int(done):,} of {self.total:,} "
                f"({100 * int(done) // self.total} %){extra}, {clock.monotonic() - self.start:.0f} s"
            )


_KNOWN_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError)


def _run(body) -> None:
    """Run a command body; data, model and setting errors become one line on stderr and exit code 2."""
    try:
        body()
    except typer.Exit:
        raise
    except MemoryError:
        fail("out of memory; use a smaller data file or smaller settings")
    except _KNOWN_ERRORS as e:  # DataError, ModelFileError, PolicyFileError, OutputError are ValueErrors
        fail(_one_line(e))


def _load_model(path: Path):
    from mpen.models.checkpoint import load_model

    return load_model(path)


def _read_for_model(
    data: Path, model, obs, action, reward, episode, time, terminal, terminal_on_last, say: bool = True
):
    """The table, the Dataset read with the model's column mapping (options override it) and the line that
    says which mapping (printed unless ``say`` is false)."""
    from mpen.data.io import read_table
    from mpen.pipeline import columns_for_model, read_for_model

    given = dict(obs=_names(obs), action=_names(action), reward=reward, episode=episode, time=time)
    given |= dict(terminal=terminal, terminal_on_last=terminal_on_last)
    cols = columns_for_model(model, **given)
    named = [f"--{k.replace('_', '-')}" for k, v in given.items() if v is not None]
    source = "the model's" + (f", with {' '.join(named)} from the command line" if named else "")
    df = read_table(data)
    dataset = read_for_model(df, model, name=str(data), **given)
    line = f"mpen: columns ({source}): {cols.describe()}"
    if say:
        _info(line)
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


@app.command()
def fit(
    data: DataOpt,
    obs: Annotated[str, Opt(help="observation columns, comma-separated (any number of numeric columns)")],
    action: Annotated[
        str, Opt(help="one column of discrete labels, or numeric columns of continuous actions")
    ],
    reward: Annotated[str, Opt(help="reward column (higher is better)")],
    out: Annotated[Path, Opt(help="model directory to write")],
    episode: EpisodeOpt = None,
    time: TimeOpt = None,
    terminal: TerminalOpt = None,
    terminal_on_last: Annotated[
        bool,
        Opt("--terminal-on-last", help="without --terminal: a negative reward on a last row is a failure"),
    ] = False,
    sort_by_time: Annotated[bool, Opt("--sort-by-time", help="order each episode's rows by --time")] = False,
    action_type: Annotated[
        ActionType, Opt(help="auto: one integer or string column = labels, else continuous")
    ] = ActionType.auto,
    preset: Annotated[
        PresetName,
        Opt(help=f"named settings, which the options below override. {presets_help()}"),
    ] = PresetName.default,
    past: Annotated[int | None, Opt(help="past lags P (default 10, at most 1,000)")] = None,
    future: Annotated[int | None, Opt(help="future reward steps F (default 25, at most 1,000)")] = None,
    state_dim: Annotated[int | None, Opt(help="size of the extracted state (default 4)")] = None,
    hidden_dim: Annotated[
        int | None, Opt(help="width of past/future networks; 0 = state_dim (default 0)")
    ] = None,
    connector: Annotated[Connector | None, Opt(help="transition connectors (default linear)")] = None,
    linear_skip: Annotated[
        bool | None,
        Opt(
            "--linear-skip/--no-linear-skip",
            help="a linear path beside every tanh layer of the network (default off)",
        ),
    ] = None,
    reward_hidden: Annotated[int | None, Opt(help="hidden width of the reward output (default 16)")] = None,
    observation_weight: Annotated[
        float | None,
        Opt(
            help="> 0: a second head also predicts the observations, its error times this weight added to "
            "the reward loss (keeps more of them in the state, irrelevant ones too; default 0 = off)"
        ),
    ] = None,
    max_epochs: Annotated[int | None, Opt(help="epoch cap (default 300)")] = None,
    patience: Annotated[int | None, Opt(help="early-stopping patience in epochs (default 20)")] = None,
    batch_size: Annotated[int | None, Opt(help="minibatch size (default 128)")] = None,
    learning_rate: Annotated[float | None, Opt(help="Adam step size (default 3e-3)")] = None,
    val_fraction: Annotated[float | None, Opt(help="share of episodes held out (default 0.2)")] = None,
    lr_schedule: Annotated[
        LRSchedule | None,
        Opt(help="constant, or cosine: decay to 1 % of --learning-rate over --max-epochs (default constant)"),
    ] = None,
    horizon_decay: Annotated[
        float | None,
        Opt(help="loss weight of horizon k is this ** k, in (0, 1]; 1 = all horizons alike (default 1)"),
    ] = None,
    weight_decay: Annotated[
        float | None, Opt(help="decoupled weight decay per step (AdamW), >= 0 (default 0)")
    ] = None,
    input_noise: Annotated[
        float | None,
        Opt(
            help="sd of Gaussian noise added to the standardized past observations in training, >= 0 "
            "(a regularizer; default 0)"
        ),
    ] = None,
    weight_average: Annotated[
        float | None,
        Opt(
            help="in [0, 1): > 0 validates and keeps a moving average of the weights over the updates, "
            "this decay per update (e.g. 0.999; default 0 = the weights themselves)"
        ),
    ] = None,
    noise_window: Annotated[
        int | None,
        Opt(
            help="> 0: weigh each reward target by 1 / its noise variance, estimated from a linear "
            "regression's squared errors over this many rows around it (noisy rows count less; default 0 "
            "= all alike)"
        ),
    ] = None,
    val_split: Annotated[
        ValSplit | None,
        Opt(
            help="validation episodes of the restarts: shared (the same for all, the lowest validation loss "
            "kept) or folds (restart k holds out the k-th block of episodes, so together they train on all; "
            "the first restart is kept for the state) (default: the preset's; shared)"
        ),
    ] = None,
    min_episode_length: Annotated[
        int | None, Opt(help="skip shorter episodes (default: the past window, P+1 rows)")
    ] = None,
    seed: Annotated[int, Opt(help="initialization, split and minibatch seed")] = 0,
    restarts: Annotated[
        int | None,
        Opt(
            min=1,
            max=64,
            help="train this many networks from different initializations (one program, the same "
            "validation episodes) and keep the one of lowest validation loss (default: the preset's; "
            "plant 4, else 1)",
        ),
    ] = None,
    forecast: Annotated[
        str | None,
        Opt(
            help="the reward forecast of a fit with restarts: 'kept' (the kept restart's) or 'mean' (the "
            "mean of every restart's; all networks are stored, the state stays the kept one's) (default: "
            "the preset's; plant mean, else kept)",
        ),
    ] = None,
    tensorboard: Annotated[
        Path | None, Opt(help="also log the losses per epoch here for TensorBoard (needs mpen[tensorboard])")
    ] = None,
) -> None:
    """Train an MPEN on a file to predict present and future rewards; write a model directory (config.json,
    weights.safetensors, metrics.csv, loss.png)."""

    def body() -> None:
        import numpy as np

        from mpen.data.io import Columns, read_dataset

        cols = Columns(
            obs=_names(obs),
            action=_names(action),
            reward=reward,
            episode=episode,
            time=time,
            terminal=terminal,
            terminal_on_last=terminal_on_last,
            sort_by_time=sort_by_time,
            action_type=action_type.value,
        )
        from mpen.presets import get_preset

        named = get_preset(preset.value)
        network = named.network_settings(
            past=past,
            future=future,
            state_dim=state_dim,
            hidden_dim=hidden_dim,
            connector=None if connector is None else connector.value,
            linear_skip=linear_skip,
            reward_hidden=reward_hidden,
            observation_weight=observation_weight,
        )
        train_set = dict(
            max_epochs=max_epochs,
            patience=patience,
            batch_size=batch_size,
            learning_rate=learning_rate,
            val_fraction=val_fraction,
            lr_schedule=None if lr_schedule is None else lr_schedule.value,
            horizon_decay=horizon_decay,
            weight_decay=weight_decay,
            val_split=None if val_split is None else val_split.value,
            input_noise=input_noise,
            weight_average=weight_average,
            noise_window=noise_window,
        )
        from mpen.deploy.files import check_not_input, check_writable
        from mpen.models.checkpoint import replace_problem

        _check_out_dir(out, replace_problem)
        check_not_input(out, [data])
        check_writable(out)
        if data.resolve().is_relative_to(out.resolve()):
            raise ValueError(f"--data {data} is inside --out {out}; write the model somewhere else")
        writer_class = _tensorboard_writer() if tensorboard is not None else None
        dataset = read_dataset(data, cols)
        _warn_unnamed_failures(dataset)

        from dataclasses import replace

        from mpen.models.checkpoint import save_model
        from mpen.pipeline import prepare_fit, train_prepared, training_files

        tcfg = named.train_config(**train_set)
        setup = prepare_fit(
            dataset,
            network,
            tcfg,
            min_episode_length,
            warn=_warn,
            restarts=named.restarts_given(restarts),
            forecast=named.forecast_given(forecast),
        )
        setup = replace(setup, preset=None if preset.value == "default" else preset.value)
        t = setup.data.transitions
        _info(f"{data}: {t.n:,} rows, {setup.data.n_episodes:,} episodes, {int(t.terminal.sum()):,} failures")
        writer = None if writer_class is None else writer_class(str(tensorboard))
        try:
            with _Progress("training", tcfg.max_epochs, "epoch") as bar:

                def progress(epoch: int, best, active) -> None:
                    bar.update(epoch + 1, f"best val loss {float(np.min(best)):.4g}")

                def history(epoch: int, train_loss, val_loss) -> None:
                    if writer is None:
                        return
                    for k in range(setup.restarts):  # NaN once a restart has stopped early
                        tag = "" if setup.restarts == 1 else f"/restart{k}"
                        if np.isfinite(train_loss[k]):
                            writer.add_scalar(f"loss/train{tag}", float(train_loss[k]), epoch + 1)
                            writer.add_scalar(f"loss/validation{tag}", float(val_loss[k]), epoch + 1)

                model = train_prepared(setup, seed, progress, history)
        finally:
            if writer is not None:
                writer.close()
        save_model(out, model, training_files(model))
        m = model.meta
        # with nothing held out (val_fraction 0, or a single episode) the epoch and the restart of lowest loss
        # on the training episodes are kept: read from what the fit recorded, not from the settings
        held = m["validation_episodes"] or any(m.get("restarts", {}).get("validation_episodes", []))
        which = "validation" if held else "training"
        _info(
            f"model in {out} (best epoch {m['best_epoch'] + 1} of {len(m['val_loss'])}, "
            f"{which} loss {m['val_loss'][m['best_epoch']]:.4g} in standardized reward units; "
            f"{len(m['validation_episodes']):,} validation episodes)"
        )
        if "restarts" in m:
            vals = m["restarts"]["best_val_loss"]
            losses = ", ".join("diverged" if v is None else f"{v:.4g}" for v in vals)
            kept = m["restarts"]["chosen"] + 1
            _info(f"kept restart {kept} of {setup.restarts}; {which} losses {losses}")
        if model.forecast_members is not None:
            n = model.n_forecast_members
            _info(f"reward forecast: the mean of {n} networks (the state: restart {kept}'s)")

    _run(body)


def _tensorboard_writer():
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise ValueError(
            "--tensorboard needs the optional extra: pip install 'mpen[tensorboard]' (tensorboardX)"
        ) from None
    return SummaryWriter


@app.command()
def evaluate(
    data: DataOpt,
    model: ModelOpt,
    out: Annotated[
        Path | None, Opt(help="write the report here: .json (the document) or .csv (a row per horizon)")
    ] = None,
    figure: Annotated[Path | None, Opt(help="write a reward-by-horizon figure here (.png)")] = None,
    split: Annotated[
        Split,
        Opt(
            help="rows to score: validation or train (the episodes fit held out or trained on; training "
            "file only), all; auto = validation on the training file, else all"
        ),
    ] = Split.auto,
    ridge_lags: Annotated[
        int | None, Opt(help="observations/actions in the ridge reference (default P+1)")
    ] = None,
    ridge_alpha: Annotated[float, Opt(help="ridge penalty")] = 1.0,
    ridge_train: Annotated[
        Path | None,
        Opt(
            help="also fit the ridge on this file (e.g. the model's training file) and score it on --data: "
            "mse_ridge_train, an out-of-sample reference (mse_ridge is fitted on the rows it scores)"
        ),
    ] = None,
    obs: ObsOverride = None,
    action: ActionOverride = None,
    reward: RewardOverride = None,
    episode: EpisodeOverride = None,
    time: TimeOverride = None,
    terminal: TerminalOverride = None,
    terminal_on_last: TerminalOnLastOverride = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Reward-prediction quality (MSE, R^2 per horizon) against the mean and a ridge regression: JSON on
    stdout, or --out as JSON or CSV; --figure draws it."""

    def body() -> None:
        from mpen.deploy.files import check_not_input, check_output, write_atomically
        from mpen.pipeline import check_ridge
        from mpen.pipeline import evaluate as evaluate_model
        from mpen.report import horizon_png, report_bytes, report_format

        fmt = report_format(out) if out is not None else "json"
        inputs = [data] + ([ridge_train] if ridge_train is not None else [])
        for path, flag in ((out, "--out"), (figure, "--figure")):
            if path is not None:
                check_not_input(path, inputs, [model], flag=flag)
                check_output(path, flag, overwrite)
        if figure is not None and figure.suffix.lower() != ".png":
            raise ValueError(f"--figure {figure}: use a .png file")
        if out is not None and figure is not None and same_path(out, figure):
            raise ValueError("--out and --figure name the same file")
        m = _load_model(model)
        check_ridge(m, ridge_lags, ridge_alpha)
        read = (data, m, obs, action, reward, episode, time, terminal, terminal_on_last)
        _, dataset, mapping = _read_for_model(*read, say=False)
        fit_on = None
        if ridge_train is not None:
            fit_on = _read_for_model(ridge_train, *read[1:], say=False)[1]
        report = evaluate_model(m, dataset, ridge_lags, ridge_alpha, split=split.value, ridge_train=fit_on)
        _info(mapping)
        _info(f"mpen: scoring {report['scored']}")
        text = report_bytes(report, fmt)
        png = horizon_png(report) if figure is not None else None
        if out is None:
            typer.echo(text.decode(), nl=False)
        else:
            write_atomically(out, text, inputs=inputs, overwrite=overwrite)
        if png is not None:
            write_atomically(figure, png, inputs=inputs, overwrite=overwrite)

    _run(body)


def same_path(a: Path, b: Path) -> bool:
    from mpen.deploy.files import same_file

    return same_file(a, b)


@app.command()
def encode(
    data: DataOpt,
    model: ModelOpt,
    out: Annotated[Path, Opt(help="CSV, Parquet or NPZ file: row, episode, time and state_0.. per row")],
    keep_columns: Annotated[
        bool,
        Opt("--keep-columns", help="write every column of --data before the states (instead of row, ...)"),
    ] = False,
    obs: ObsOverride = None,
    action: ActionOverride = None,
    reward: RewardOverride = None,
    episode: EpisodeOverride = None,
    time: TimeOverride = None,
    terminal: TerminalOverride = None,
    terminal_on_last: TerminalOnLastOverride = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """The recalled MPEN state for every row of a file (the state for acting at that row), in file order."""

    def body() -> None:
        import numpy as np
        import pandas as pd

        from mpen.data.io import file_format, write_table
        from mpen.deploy.files import check_not_input, check_output
        from mpen.pipeline import encode as encode_states

        file_format(out)
        check_not_input(out, [data], [model])
        check_output(out, "--out", overwrite)
        m = _load_model(model)
        df, dataset, _ = _read_for_model(
            data, m, obs, action, reward, episode, time, terminal, terminal_on_last
        )
        states = encode_states(m, dataset)
        order = np.argsort(dataset.rows)
        state_cols = {f"state_{j}": states[order, j] for j in range(states.shape[1])}
        if keep_columns:
            clash = [c for c in state_cols if c in df.columns]
            if clash:
                raise ValueError(f"--keep-columns: --data already has a column {clash[0]!r}")
            table = df.assign(**state_cols)
        else:
            cols: dict = {"row": dataset.rows[order]}
            c = dataset.columns
            if c.episode:
                ids = np.asarray(dataset.episode_ids, dtype=object)[dataset.transitions.episode]
                cols[c.episode] = pd.array(ids[order].tolist())
            if c.time and dataset.times is not None:
                cols[c.time] = dataset.times[order]
            table = pd.DataFrame(cols | state_cols)
        write_table(out, table, inputs=[data], overwrite=overwrite)

    _run(body)


@app.command()
def plan(
    data: DataOpt,
    model: ModelOpt,
    out: Annotated[Path, Opt(help="policy directory to write (load it with mpen.load_policy)")],
    method: Annotated[
        Method,
        Opt(
            help="policy iteration on a grid whose edges are fixed (= the robust uniform range of the "
            "states), uniform, sigma or quantile; or nfq (fitted Q iteration on the continuous state), "
            "rcnn (a policy trained through the MPEN), mpc (plans scored through the MPEN at every step) "
            "or lqr (a linear regulator on the state that keeps chosen observables at a set-point)"
        ),
    ] = Method.fixed,
    gamma: Annotated[float | None, Opt(help="discount (default 0.9; rcnn, mpc: 1.0)")] = None,
    bins: Annotated[int | None, Opt(help="grid: bins per state dimension (default 8, at least 2)")] = None,
    min_count: Annotated[
        int | None, Opt(help="grid: pairs tried fewer times count as failure (default 5)")
    ] = None,
    failure_prior: Annotated[
        float | None, Opt(help="grid: failure pseudo-counts per pair (default 0.02)")
    ] = None,
    iterations: Annotated[int | None, Opt(help="nfq: fitted Q iterations (default 100)")] = None,
    horizon: Annotated[
        int | None, Opt(help="rcnn, mpc: steps through the future network (default F+1, at most 1,000)")
    ] = None,
    steps: Annotated[
        int | None, Opt(help="nfq: optimizer steps per iteration (default 100); rcnn: policy steps (1,500)")
    ] = None,
    ensemble: Annotated[int | None, Opt(help="nfq: Q networks fitted side by side (default 1)")] = None,
    pessimism: Annotated[
        float | None,
        Opt(
            help="nfq with --ensemble: act on the members' mean Q less this many standard deviations; rcnn "
            "and mpc with --members: maximize the networks' mean predicted reward less this many deviations"
        ),
    ] = None,
    members: Annotated[
        bool,
        Opt(
            help="rcnn: train through every network of a model fitted with restarts and --forecast mean "
            "(--preset plant), acting on the kept one's state; mpc: score plans by all those networks"
        ),
    ] = False,
    candidates: Annotated[
        str | None,
        Opt(
            help="mpc: the plans scored at every step: nudge (each action once, then the rest action; the "
            "default), held (each action throughout) or both"
        ),
    ] = None,
    rest_action: Annotated[
        str | None,
        Opt(
            help="mpc nudge: the action after the first step, a label or comma-separated numbers (default: "
            "the zero action of a continuous action set)"
        ),
    ] = None,
    with_observation: Annotated[
        bool, Opt(help="nfq: the Q network sees the current observation beside the recalled state")
    ] = False,
    regulate: Annotated[
        str | None,
        Opt(
            help="lqr: the observation columns to keep at their set-point and the cost weight of each, "
            "COLUMN=WEIGHT,... (weights per squared unit of the column; default: every column, weight 1)"
        ),
    ] = None,
    setpoint: Annotated[
        str | None, Opt(help="lqr: target values of regulated columns, COLUMN=VALUE,... (default 0)")
    ] = None,
    action_values: Annotated[
        str | None,
        Opt(
            help="lqr: each action label's input value, LABEL=VALUE,... with 0 the action without force, "
            "e.g. left=-10,none=0,right=10 (default: numeric labels centred on their range, 0,1,2 -> -1,0,1)"
        ),
    ] = None,
    action_weight: Annotated[
        float | None,
        Opt(help="lqr: cost of a force of one gap between action values, beside the weights (default 1)"),
    ] = None,
    deadband: Annotated[
        float | None,
        Opt(
            help="lqr: the action of value 0 where the regulator's force is below this many gaps between "
            "action values (default 0.05; 0 without an action of value 0)"
        ),
    ] = None,
    ridge: Annotated[
        float | None, Opt(help="lqr: ridge term of the least-squares fits, relative (default 1e-6)")
    ] = None,
    fit_horizon: Annotated[
        int | None,
        Opt(
            help="lqr: steps ahead the state's model is refined to predict the regulated observables "
            f"(default 10, at most {MAX_FIT_HORIZON}; 1: one-step fits)"
        ),
    ] = None,
    seed: Annotated[int, Opt(help="random seed of the nfq / rcnn network (same seed, same policy)")] = 0,
    incumbent: Annotated[
        Path | None,
        Opt(
            help="the policy deployed now: keep it unless the off-policy estimate on --data (--eval-method) "
            "rates the new one better beyond doubt (its ci_low above the incumbent's value); --out gets the "
            "one kept"
        ),
    ] = None,
    eval_gamma: Annotated[
        float, Opt(help="--incumbent: discount of the off-policy estimates, in (0, 1)")
    ] = 0.99,
    bootstrap: Annotated[int, Opt(help="--incumbent: bootstrap replicates of the estimates")] = 20,
    eval_method: Annotated[
        str, Opt(help="--incumbent: the off-policy method, fqe or model (as `mpen evaluate-policy --method`)")
    ] = "fqe",
    fqe_iterations: FQEIterationsOpt = 0,
    fqe_steps: FQEStepsOpt = 20,
    model_lags: ModelLagsOpt = 1,
    model_steps: ModelStepsOpt = 60000,
    action_levels: Annotated[
        str | None,
        Opt(
            help="continuous actions: comma-separated levels per action dimension; the policy chooses among "
            "their product set, e.g. -1,0,1 (the default) gives 27 actions for 3 action columns"
        ),
    ] = None,
    obs: ObsOverride = None,
    action: ActionOverride = None,
    reward: RewardOverride = None,
    episode: EpisodeOverride = None,
    time: TimeOverride = None,
    terminal: TerminalOverride = None,
    terminal_on_last: TerminalOnLastOverride = None,
) -> None:
    """Plan on the recalled states and write a policy directory: a grid with policy iteration (--method
    fixed, uniform, sigma or quantile), neural fitted Q iteration (nfq), a policy trained through the
    MPEN's future network (rcnn), model-predictive control through the MPEN at every step (mpc), or a linear
    regulator on the state that keeps the --regulate observables at their set-point (lqr; discrete actions,
    each label's input value from --action-values or the label itself); the planners are the table of
    mpen.planners. Continuous actions (every method but lqr): the policy chooses among a discrete set of
    actions (--action-levels) and emits the chosen action's vector; every logged action counts as the set's
    nearest (rcnn feeds the MPEN the set's actions weighted by the policy's probabilities)."""

    def body() -> None:
        from mpen.deploy.files import check_not_input, check_writable
        from mpen.deploy.limits import MAX_LAGS
        from mpen.deploy.policy import replace_problem, save_policy
        from mpen.pipeline import plan as plan_policy
        from mpen.planners.common import action_grid

        planner, fixed = planners.resolve(method.value)
        given = {"gamma": gamma, "bins": bins, "min_count": min_count, "failure_prior": failure_prior}
        given |= {"iterations": iterations, "horizon": horizon, "steps": steps}
        given |= {"ensemble": ensemble, "pessimism": pessimism, "members": True if members else None}
        given |= {"candidates": candidates, "rest_action": rest_action}
        given |= {"regulate": regulate, "setpoint": setpoint, "action_values": action_values}
        given |= {"action_weight": action_weight, "deadband": deadband, "ridge": ridge}
        given |= {"fit_horizon": fit_horizon}
        given = {k: v for k, v in given.items() if v is not None}
        wrong = [k for k in given if k not in planner.options]
        if wrong:
            options = ", ".join(f"--{k.replace('_', '-')}" for k in wrong)
            takes = ", ".join(f"--{k.replace('_', '-')}" for k in planner.options)
            raise ValueError(f"{options}: not an option of --method {method.value} (it takes {takes})")
        _at_least("--bins", bins, 2)
        _at_least("--min-count", min_count, 1)
        _at_least("--iterations", iterations, 1)
        _at_least("--horizon", horizon, 1)
        _at_least("--steps", steps, 1)
        _at_least("--ensemble", ensemble, 1)
        _at_least("--pessimism", pessimism, 0.0)
        if pessimism is not None and not math.isfinite(pessimism):
            raise ValueError(f"--pessimism must be finite, got {pessimism}")
        if horizon is not None and horizon > MAX_LAGS:
            raise ValueError(f"--horizon must be at most {MAX_LAGS:,}, got {horizon:,}")
        if failure_prior is not None and not 0 <= failure_prior < float("inf"):
            raise ValueError(f"--failure-prior must be finite and >= 0, got {failure_prior}")
        undiscounted = planner.name in ("rcnn", "mpc")  # a sum of predicted rewards over a finite horizon
        if gamma is not None and not (0 < gamma <= 1 if undiscounted else 0 <= gamma < 1):
            allowed = "(0, 1]" if undiscounted else "[0, 1)"
            raise ValueError(f"--gamma must be in {allowed} for --method {method.value}, got {gamma}")
        settings = planner.settings(**given, **fixed)
        if with_observation and planner.name != "nfq":
            raise ValueError(f"--with-observation: not an option of --method {method.value} (nfq takes it)")
        _check_out_dir(out, replace_problem)
        check_not_input(out, [data], [model] + ([incumbent] if incumbent is not None else []))
        check_writable(out)
        fqe_cfg = old = None
        if incumbent is not None:
            from mpen.deploy.policy import load_policy
            from mpen.offpolicy import check_comparable

            fqe_cfg = _estimate_settings(
                eval_method, eval_gamma, bootstrap, fqe_iterations, fqe_steps, 0.9, model_lags, model_steps
            )
            old = load_policy(incumbent)
        m = _load_model(model)
        action_set = None
        if action_levels is not None:
            if m.discrete:
                raise ValueError("--action-levels is for models trained on continuous actions")
            action_set = action_grid(_levels(action_levels), m.config.action_dim)
        if not m.discrete and incumbent is not None:
            raise ValueError("--incumbent compares policies of discrete actions; this model's are continuous")
        check = getattr(planner.load(), "check", None)  # a planner's settings against the model (lqr)
        if check is not None:
            from mpen.pipeline import columns_for_model

            try:
                names = list(columns_for_model(m, obs=_names(obs)).obs)
            except ValueError:
                names = None  # reading the data says why
            if names is not None:
                check(m, settings, names)
        _, dataset, _ = _read_for_model(
            data, m, obs, action, reward, episode, time, terminal, terminal_on_last
        )
        if planner.needs_rewards:  # refused at once, the hint in its one line (not warned, then refused)
            from mpen.data.failures import check_reward_signal

            check_reward_signal(dataset.transitions)
        _warn_unnamed_failures(dataset)
        if old is not None:
            check_comparable(old, dataset.columns.obs, m.action_labels)
        if planner.work is None:
            policy = plan_policy(m, dataset, method.value, settings, seed, None, action_set, with_observation)
        else:
            field, unit = planner.work
            with _Progress(planner.name, getattr(settings, field), unit) as bar:
                policy = plan_policy(
                    m,
                    dataset,
                    method.value,
                    settings,
                    seed,
                    lambda k, n: bar.update(k),
                    action_set,
                    with_observation,
                )
        if old is not None:
            from mpen.offpolicy import choose

            with _estimate_bar(fqe_cfg) as bar:
                kept, record = choose(old, policy, dataset, fqe_cfg, seed, lambda k, n: bar.update(k))
            inc, cand = record["incumbent"], record["candidate"]
            _info(
                f"mpen: off-policy estimates (gamma {eval_gamma}): incumbent {inc['value']:.4g} "
                f"[{inc['ci_low']:.4g}, {inc['ci_high']:.4g}], new {cand['value']:.4g} "
                f"[{cand['ci_low']:.4g}, {cand['ci_high']:.4g}]; kept the "
                + ("new policy" if record["kept"] == "candidate" else "incumbent")
            )
            if record["kept"] == "incumbent":
                save_policy(out, kept)
                _info(f"incumbent policy kept in {out} (both estimates in its policy.json, meta.deployment)")
                return
            policy = kept
        save_policy(out, policy)
        meta = policy.meta
        if policy.controller == "table":
            _info(
                f"policy in {out} ({meta['visited_cells']:,} of {meta['cells']:,} cells visited, "
                f"{meta['transitions']:,} transitions, {meta['iterations']} policy iterations)"
            )
        elif policy.controller == "lqr":
            _info(
                f"lqr policy in {out} (regulating {', '.join(meta['lqr']['regulate'])}; closed-loop spectral "
                f"radius of the model {meta['closed_loop_radius']:.4g}; fitted on {meta['rows']:,} rows)"
            )
        elif policy.controller == "mpc":
            c = policy.mpc
            _info(
                f"mpc policy in {out} ({len(c.plans):,} plans of {c.horizon} steps, scored by {c.n_members} "
                f"network{'s' if c.n_members > 1 else ''} at every step)"
            )
        else:
            used = meta.get("transitions", meta.get("start_states"))
            _info(f"{planner.name} policy in {out} (trained on {used:,} rows)")

    _run(body)


BootstrapOpt = Annotated[
    int, Opt(help="bootstrap replicates over episodes, each a refit of FQE (0 = no interval)")
]
FQEIterationsOpt = Annotated[
    int, Opt("--fqe-iterations", help="FQE iterations (0 = 5 / (1 - gamma), enough to reach the horizon)")
]
FQEStepsOpt = Annotated[int, Opt("--fqe-steps", help="FQE optimizer steps per iteration")]
ModelLagsOpt = Annotated[
    int,
    Opt("--model-lags", help="--method model: earlier rows the one-step model sees beside the current one"),
]
ModelStepsOpt = Annotated[int, Opt("--model-steps", help="--method model: Adam steps of each one-step model")]
LevelOpt = Annotated[float, Opt(help="central mass of the bootstrap interval")]


def _fqe_settings(gamma: float, bootstrap: int, iterations: int, steps: int, level: float):
    """FQEConfig of the evaluate-policy / plan --incumbent options (ValueError with the option's name)."""
    from mpen.rl.fqe import FQEConfig

    if not 0 < gamma < 1:
        raise ValueError(f"--gamma must be in (0, 1), got {gamma}")
    _at_least("--bootstrap", bootstrap, 0)
    _at_least("--fqe-iterations", iterations, 0)
    _at_least("--fqe-steps", steps, 1)
    if not 0 < level < 1:
        raise ValueError(f"--level must be in (0, 1), got {level}")
    return FQEConfig(gamma=gamma, bootstrap=bootstrap, iterations=iterations, steps=steps, level=level)


def _estimate_settings(
    method: str,
    gamma: float,
    bootstrap: int,
    iterations: int,
    steps: int,
    level: float,
    lags: int,
    model_steps: int,
):
    """The settings of the off-policy method named by --method / --eval-method: FQEConfig (fqe) or
    ModelEvalConfig (model); ValueError with the option's name."""
    from mpen.offpolicy import METHODS

    if method not in METHODS:
        raise ValueError(f"the off-policy method must be one of {', '.join(METHODS)}, got {method!r}")
    fqe_cfg = _fqe_settings(gamma, bootstrap, iterations, steps, level)
    if method == "fqe":
        return fqe_cfg
    from mpen.rl.model_ope import ModelEvalConfig

    _at_least("--model-lags", lags, 0)
    _at_least("--model-steps", model_steps, 1)
    return ModelEvalConfig(gamma=gamma, bootstrap=bootstrap, level=level, lags=lags, steps=model_steps)


def _estimate_bar(cfg) -> _Progress:
    """The progress bar of an off-policy estimate: FQE's iterations or the one-step models' steps."""
    if hasattr(cfg, "n_iterations"):
        return _Progress("fitted Q evaluation", cfg.n_iterations, "iteration")
    return _Progress("one-step models of the log", cfg.steps, "step")


def _estimate_with_progress(policies: list, dataset, cfg, seed: int, features: str = "state") -> list[dict]:
    from mpen.offpolicy import estimate

    with _estimate_bar(cfg) as bar:
        return estimate(policies, dataset, cfg, seed, features, lambda k, n: bar.update(k))


@app.command("evaluate-policy")
def evaluate_policy(
    data: DataOpt,
    policy: Annotated[Path, Opt("--policy", help="policy directory written by `mpen plan`")],
    gamma: Annotated[float, Opt(help="discount of the value estimated, in (0, 1)")],
    out: Annotated[Path, Opt(help="JSON file to write: gamma, value, ci_low, ci_high, episodes, method")],
    bootstrap: BootstrapOpt = 20,
    seed: Annotated[int, Opt(help="random seed of the fits and the resampling (same seed, same result)")] = 0,
    fqe_iterations: FQEIterationsOpt = 0,
    fqe_steps: FQEStepsOpt = 20,
    level: LevelOpt = 0.9,
    method: Annotated[
        str,
        Opt(
            help="fqe (fitted Q evaluation of the policy's value) or model (the policy rolled out through "
            "one-step models of the log, one per bootstrap resample)"
        ),
    ] = "fqe",
    model_lags: ModelLagsOpt = 1,
    model_steps: ModelStepsOpt = 60000,
    features: Annotated[
        str,
        Opt(
            help="fqe: inputs of the evaluation's Q function: state (the policy's recalled state), state+obs "
            "(and the observation), state+stack (and the previous observation and action)"
        ),
    ] = "state",
    obs: ObsOverride = None,
    action: ActionOverride = None,
    reward: RewardOverride = None,
    episode: EpisodeOverride = None,
    time: TimeOverride = None,
    terminal: TerminalOverride = None,
    terminal_on_last: TerminalOnLastOverride = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Off-policy evaluation: the expected discounted return of a policy from the first rows of a log's
    episodes, estimated by fitted Q evaluation on the logged transitions (the policy's own recall encodes
    the log), with a bootstrap interval over episodes. No plant needed; see docs/off-policy-evaluation.md."""

    def body() -> None:
        from mpen.deploy.files import check_not_input, check_output, write_atomically
        from mpen.deploy.policy import load_policy
        from mpen.offpolicy import FEATURES, policy_columns, read_for_policy

        cfg = _estimate_settings(
            method, gamma, bootstrap, fqe_iterations, fqe_steps, level, model_lags, model_steps
        )
        if features not in FEATURES:
            raise ValueError(f"--features must be one of {', '.join(FEATURES)}, got {features!r}")
        if out.suffix.lower() != ".json":
            raise ValueError(f"--out {out}: use a .json file")
        check_not_input(out, [data], [policy])
        check_output(out, "--out", overwrite)
        p = load_policy(policy)
        given = dict(obs=_names(obs), action=_names(action), reward=reward, episode=episode, time=time)
        given |= dict(terminal=terminal, terminal_on_last=terminal_on_last)
        dataset = read_for_policy(data, p, **given)
        _info(f"mpen: columns: {policy_columns(p, **given).describe()}")
        _warn_unnamed_failures(dataset)
        (result,) = _estimate_with_progress([p], dataset, cfg, seed, features)
        doc = result | {"data": str(data), "policy": str(policy)}
        doc_text = json.dumps(doc, indent=1, allow_nan=False) + "\n"
        write_atomically(out, doc_text, inputs=[data], overwrite=overwrite)
        said = (
            f"value {result['value']:.4g} ({100 * cfg.level:.0f} % interval [{result['ci_low']:.4g}, "
            f"{result['ci_high']:.4g}]) from {result['episodes']:,} episodes in {out}"
        )
        if result["outside"] is not None:
            said += (
                f"; the Q fits lie outside the feasible values on {100 * result['outside']:.0f} % of the "
                "rows (high: a diverged fit, see studies/off_policy/README.md)"
            )
        _info(said)

    _run(body)


@app.command()
def simulate(
    out: Annotated[Path, Opt(help="CSV, Parquet or NPZ file to write")],
    episodes: Annotated[
        int | None, Opt(help="episodes with uniformly random actions (default: cartpole 1000, ib 30)")
    ] = None,
    behaviour_episodes: Annotated[int, Opt(help="episodes of the epsilon-greedy --controller")] = 0,
    controller: Annotated[
        str,
        Opt(
            help="the behaviour episodes' controller: linear (sees the full state, balances) or pd (the "
            "observed angle only: balances a few hundred steps at --epsilon 0.2, then the cart drifts off)"
        ),
    ] = "linear",
    epsilon: Annotated[
        float | None,
        Opt(help="random-action probability of the controller (default 0.1), or around --action (ib, 0)"),
    ] = None,
    max_steps: Annotated[
        int | None, Opt(help="episodes are truncated after this many rows (default: cartpole 500, ib 1000)")
    ] = None,
    view: Annotated[View, Opt(help="partial (x, x_dot, theta) or full (also theta_dot)")] = View.partial,
    seed: Annotated[int, Opt(help="random seed (same seed, same file)")] = 0,
    distractors: Annotated[
        int, Opt(help="irrelevant observables appended as columns d_* (mpen.envs.distractors)")
    ] = 0,
    plant: Annotated[str, Opt(help="cartpole, or ib (the Industrial Benchmark)")] = "cartpole",
    setpoint: Annotated[
        str | None, Opt(help="ib: setpoint p in [0, 100], or several (10,50,90) taken in turn by episode")
    ] = None,
    action: Annotated[
        str | None, Opt(help="ib: a constant action dv,dg,dh in [-1, 1] instead of uniformly random ones")
    ] = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Write a cart-pole log (episode, t, observations, action, reward, terminal) from mpen's simulator, or
    an Industrial Benchmark log (episode, t, p, v, g, h, f, c, delta_v, delta_g, delta_h, reward)."""

    def body() -> None:
        from mpen.data.io import file_format
        from mpen.data.simulate import distractor_columns, simulate_cartpole, write_dataset
        from mpen.deploy.files import check_output

        file_format(out)
        check_output(out, "--out", overwrite)
        if plant == "ib":
            given = {"--behaviour-episodes": behaviour_episodes, "--distractors": distractors}
            bad = [name for name, value in given.items() if value] + (["--view"] if view != "partial" else [])
            bad += ["--controller"] if controller != "linear" else []
            if bad:
                raise ValueError(f"{', '.join(bad)} only for --plant cartpole")
            _simulate_ib(out, episodes, max_steps, epsilon, seed, setpoint, action, overwrite)
            return
        if plant != "cartpole":
            raise ValueError(f"--plant must be cartpole or ib, got {plant!r}")
        if setpoint is not None or action is not None:
            raise ValueError("--setpoint and --action only for --plant ib")
        episodes_ = 1000 if episodes is None else episodes
        max_steps_ = 500 if max_steps is None else max_steps
        epsilon_ = 0.1 if epsilon is None else epsilon
        if distractors < 0:
            raise ValueError(f"--distractors must be at least 0, got {distractors}")
        if controller not in ("linear", "pd"):
            raise ValueError(f"--controller must be linear or pd, got {controller!r}")
        columns = 7 + (view.value == "full") + distractors
        _check_log_memory(episodes_ + behaviour_episodes, max_steps_, columns, "--distractors")
        extra = distractor_columns(distractors, seed) if distractors else None
        with _Progress("simulating", episodes_ + behaviour_episodes, "episode") as bar:
            args = (episodes_, behaviour_episodes, epsilon_, max_steps_, seed, view.value, extra)
            df = simulate_cartpole(*args, progress=bar.update, controller=controller)
        write_dataset(out, df, overwrite=overwrite)
        _info(f"{len(df):,} rows, {df['episode'].nunique():,} episodes in {out}")

    _run(body)


class Retrain(StrEnum):
    geometric = "geometric"
    never = "never"


MAX_ENV_KWARGS_BYTES = 64 * 1024  # --env-kwargs


@app.command()
def learn(
    env: Annotated[
        str, Opt(help="gymnasium environment id (mpen's own: mpen/CartPolePO-v0, mpen/CartPole-v0)")
    ],
    out: Annotated[
        Path, Opt(help="new directory: policy/, model/, log.csv, history.csv, history.png, learn.json")
    ],
    env_kwargs: Annotated[
        str | None, Opt(help="JSON object of gymnasium.make keyword arguments, e.g. '{\"distractors\": 4}'")
    ] = None,
    method: Annotated[
        str, Opt(help="the planner of every block (as mpen plan --method): lqr, nfq, fixed, mpc, ...")
    ] = "lqr",
    random: Annotated[
        int, Opt(help="random-action transitions before the first plan (the network's data)")
    ] = 2000,
    budget: Annotated[int, Opt(help="transitions of the planned policy (exploring) after them")] = 8000,
    replan_every: Annotated[int, Opt(help="transitions per block: a new plan after each")] = 1000,
    epsilon: Annotated[float, Opt(help="random-action probability while acting")] = 0.15,
    retrain: Annotated[
        Retrain,
        Opt(help="fit the network again on all data once the online transitions reach --random, 2x, 4x, ..."),
    ] = Retrain.geometric,
    max_epochs: Annotated[int, Opt(help="epoch cap of every fit of the network")] = 150,
    hidden_dim: Annotated[int, Opt(help="width of the network's past and future parts")] = 24,
    state_dim: Annotated[int, Opt(help="size of the state")] = 4,
    past: Annotated[int, Opt(help="past lags the state reads")] = 10,
    future: Annotated[int, Opt(help="future lags of the rewards (and observations) it predicts")] = 25,
    observation_weight: Annotated[
        float, Opt(help="weight of the head that also predicts the observations (0: rewards only)")
    ] = 0.1,
    regulate: Annotated[
        str | None, Opt(help="lqr: COLUMN=WEIGHT,... observations kept at their set-point (default: all, 1)")
    ] = None,
    setpoint: Annotated[str | None, Opt(help="lqr: COLUMN=VALUE,... (default 0)")] = None,
    action_values: Annotated[
        str | None, Opt(help="lqr: LABEL=VALUE,... the input value of each action (default: numeric labels)")
    ] = None,
    fit_horizon: Annotated[
        int | None, Opt(help="lqr: steps ahead the model of the state is refined to predict (default 10)")
    ] = None,
    eval_runs: Annotated[
        int, Opt(help="greedy test runs of each block's policy on a second instance of the env (not data)")
    ] = 0,
    eval_cap: Annotated[int, Opt(help="steps of a test run at most")] = 10_000,
    seed: Annotated[int, Opt(help="random seed (same seed, same run)")] = 0,
) -> None:
    """The closed loop on a plant: random-action data, an MPEN fitted to it, then blocks of a policy planned
    on all data so far (--method) acting on the plant, the network refitted as data grows; every transition
    counted. Writes the last policy and model, the log and one history row per block."""

    def body() -> None:
        import dataclasses
        import time as wall

        import gymnasium

        from mpen.deploy.files import absent_or_empty, parse_json
        from mpen.learn import LearnConfig, write_result
        from mpen.learn import learn as run_learn
        from mpen.planners import resolve
        from mpen.provenance import provenance
        from mpen.registration import register_envs

        if absent_or_empty(out):
            raise ValueError(f"--out {out} exists and is not an empty directory; not replacing it")
        resolve(method)
        lqr_given = {
            "regulate": regulate,
            "setpoint": setpoint,
            "action_values": action_values,
            "fit_horizon": fit_horizon,
        }
        plan = {k: v for k, v in lqr_given.items() if v is not None}
        if plan and method != "lqr":
            raise ValueError(f"--{next(iter(plan)).replace('_', '-')} is an lqr option; --method is {method}")
        if plan:
            resolve("lqr")[0].settings(**plan)  # its checks, before any plant step
        if env_kwargs is not None and len(env_kwargs.encode()) > MAX_ENV_KWARGS_BYTES:
            raise ValueError(f"--env-kwargs is longer than {MAX_ENV_KWARGS_BYTES:,} bytes")
        kwargs = parse_json(env_kwargs.encode(), "--env-kwargs", ValueError) if env_kwargs else {}
        if not isinstance(kwargs, dict):
            raise ValueError("--env-kwargs must be a JSON object")
        network = {"hidden_dim": hidden_dim, "state_dim": state_dim, "past": past, "future": future}
        network["observation_weight"] = observation_weight
        cfg = LearnConfig(
            random=random,
            budget=budget,
            replan_every=replan_every,
            epsilon=epsilon,
            method=method,
            plan=plan,
            network=network,
            max_epochs=max_epochs,
            retrain=retrain.value,
            eval_runs=eval_runs,
            eval_cap=eval_cap,
            seed=seed,
        )
        register_envs()
        try:
            plant = gymnasium.make(env, **kwargs)
            tester = gymnasium.make(env, **kwargs) if eval_runs else None
        except (gymnasium.error.Error, TypeError, ValueError) as e:
            raise ValueError(f"--env {env}: {_one_line(e)}") from None
        start = wall.perf_counter()
        with _Progress("learning", budget, "online transitions") as bar:

            def block(row: dict) -> None:
                shown = f"longest episode {row.get('block_longest', '-')}"
                if "eval_median" in row:
                    shown += f", test median {row['eval_median']:,.0f}"
                bar.update(row["online"], shown)

            shown = {"at": -math.inf}

            def epoch(n: int) -> None:  # a plain line at most every MPEN_PROGRESS_SECONDS, the first at once
                if clock.monotonic() - shown["at"] >= bar.every:
                    shown["at"] = clock.monotonic()
                    _info(f"mpen: learning: fitting the network, epoch {n + 1:,} of at most {max_epochs:,}")

            result = run_learn(plant, cfg, tester, progress=block, say=_info, epoch=epoch)
        info = {
            "env": env,
            "env_kwargs": kwargs,
            "settings": {**dataclasses.asdict(cfg), "plan": dict(cfg.plan)},
            "transitions": len(result.log),
            "wall_seconds": wall.perf_counter() - start,
            "provenance": provenance(),
        }
        write_result(out, result, info)
        _info(f"{len(result.log):,} transitions; policy, model and log in {out}")

    _run(body)


LOG_ROW_BYTES = 256  # per simulated row: the plant's state and the per-step lists before the table
LOG_VALUE_BYTES = 64  # per value of the table: its column, the CSV/Parquet text and the written bytes
LOG_COLUMN_BYTES = 16 * 1024  # per column: the generator's state, pandas' column and writer overhead


def _check_log_memory(episodes: int, max_steps: int, columns: int, wide: str) -> None:
    """Refuse a log whose rows (at most ``episodes`` x ``max_steps``) and ``columns`` would pass the memory
    limit, before anything is simulated; ``wide`` names the option that adds columns."""
    rows = max(0, episodes) * max(0, max_steps)  # the simulators refuse counts below 1 with their names
    need = rows * (LOG_ROW_BYTES + LOG_VALUE_BYTES * columns) + LOG_COLUMN_BYTES * columns
    check_memory(
        need,
        f"a log of up to {rows:,} rows ({episodes:,} episodes x {max_steps:,} steps) and {columns:,} columns",
        f"use fewer --episodes, a smaller --max-steps or fewer {wide}",
    )


def _simulate_ib(
    out: Path, episodes, max_steps, epsilon, seed: int, setpoint, action, overwrite: bool = False
) -> None:
    """`mpen simulate --plant ib`: check the options, then write the log."""
    from mpen.data.io import write_table
    from mpen.data.simulate_ib import simulate_ib

    points = _numbers(setpoint, "--setpoint") if setpoint is not None else [50.0]
    constant = _numbers(action, "--action") if action is not None else None
    episodes_ = 30 if episodes is None else episodes
    max_steps_ = 1000 if max_steps is None else max_steps
    _check_log_memory(episodes_, max_steps_, 12, "--setpoint values")
    df = simulate_ib(episodes_, max_steps_, points, seed, constant, 0.0 if epsilon is None else epsilon)
    write_table(out, df, overwrite=overwrite)
    _info(f"{len(df):,} rows, {df['episode'].nunique():,} episodes in {out}")


from mpen.cli_claims import claims_app  # noqa: E402  (its own module: the command line of mpen.preregistered)

app.add_typer(claims_app, name="claims")

if __name__ == "__main__":
    app()
