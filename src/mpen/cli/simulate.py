"""`mpen simulate`: cart-pole and Industrial Benchmark logs from mpen's simulators."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

from mpen.cli.common import Opt, OverwriteOpt, Progress, note, parse_numbers, run_body
from mpen.deploy.limits import check_memory


class View(StrEnum):
    partial = "partial"
    full = "full"


# size: typer reads the command's options from this signature (one parameter per option)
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
        with Progress("simulating", episodes_ + behaviour_episodes, "episode") as bar:
            args = (episodes_, behaviour_episodes, epsilon_, max_steps_, seed, view.value, extra)
            df = simulate_cartpole(*args, progress=bar.update, controller=controller)
        write_dataset(out, df, overwrite=overwrite)
        note(f"{len(df):,} rows, {df['episode'].nunique():,} episodes in {out}")

    run_body(body)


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

    points = parse_numbers(setpoint, "--setpoint") if setpoint is not None else [50.0]
    constant = parse_numbers(action, "--action") if action is not None else None
    episodes_ = 30 if episodes is None else episodes
    max_steps_ = 1000 if max_steps is None else max_steps
    _check_log_memory(episodes_, max_steps_, 12, "--setpoint values")
    df = simulate_ib(episodes_, max_steps_, points, seed, constant, 0.0 if epsilon is None else epsilon)
    write_table(out, df, overwrite=overwrite)
    note(f"{len(df):,} rows, {df['episode'].nunique():,} episodes in {out}")
