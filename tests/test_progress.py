"""Progress while a run computes: a task's reports, the lines the driver writes when stderr is a file, the
rate of those lines, and --quiet."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import time

import numpy as np
from rich.console import Console

from mpen.experiments.conditions.base import RunContext
from mpen.experiments.protocol import point_summary
from mpen.experiments.runner import progress as pg

TINY_RUN = [
    "reproduce", "--conditions", "full", "--trials", "2", "--chunk", "1", "--budget", "3000",
    "--eval-runs", "2", "--workers", "1", "--set", "protocol.eval_cap=400",
]  # fmt: skip


def test_point_summary_median_and_solved():
    steps = np.array([[400, 400, 400], [10, 30, 20], [400, 5, 400]])
    s = point_summary(steps, 400)
    assert s == {"balanced_median": 400.0, "solved": 1}  # medians 400, 20, 400 -> 400; one trial all at cap


def test_task_progress_writes_epochs_and_points(tmp_path):
    path = tmp_path / "t.json"
    rep = pg.TaskProgress(
        path, "mpen", (5, 6, 7, 8, 9), budget=4000, max_epochs=50, training_share=0.4, retrain_epochs=20
    )
    assert json.loads(path.read_text())["stage"] == "starting"
    ctx = RunContext(rep)
    ctx.epoch_cb(0, np.zeros(5), np.array([1, 1, 0, 1, 0], bool))
    state = json.loads(path.read_text())  # the first report after the start waits for WRITE_SECONDS
    assert state["stage"] in ("starting", "training")
    ctx.point_cb(2000, {"balanced_median": 37.0, "solved": 1})
    state = json.loads(path.read_text())  # curve points are always written
    assert state | {"time": 0} == {
        "condition": "mpen", "seeds": [5, 9], "trials": 5, "budget": 4000, "max_epochs": 50,
        "retrain_epochs": 20, "training_share": 0.4, "stage": "curve", "epoch": 1, "active": 3,
        "transitions": 2000, "balanced_median": 37.0, "solved": 1, "time": 0,
    }  # fmt: skip
    text = pg.describe(state)
    assert text == "mpen 5-9: 2,000/4,000 transitions, median 37 steps, 1/5 solved"
    assert pg.fraction(state) == 0.4 + 0.6 * 0.5
    assert pg.fraction(state | {"stage": "training", "epoch": 25}) == 0.4 * 0.5
    rep("epoch", {"epoch": 6, "active": np.ones(4, bool)})  # after a curve point: a retraining, its own cap
    again = rep.state
    assert again["stage"] == "retraining" and pg.fraction(again) == pg.fraction(state)  # no step back
    assert pg.describe(again) == "mpen 5-9: retraining at 2,000/4,000 transitions, epoch 7/20 (4 networks)"


def test_reporter_rate_heartbeat_and_eta(tmp_path, monkeypatch):
    monkeypatch.setenv("MPEN_PROGRESS_SECONDS", "0.05")
    out = io.StringIO()
    console = Console(file=out, width=200)  # not a terminal: plain lines
    rep = pg.Reporter(tmp_path / "p", total=2, console=console)
    with rep:
        task = pg.TaskProgress(rep.path("0"), "full", (0,), budget=1000, max_epochs=1)
        task("point", {"transitions": 500, "balanced_median": 12.0, "solved": 0})
        time.sleep(0.5)
        rep.task_done("0", "[1/2] first done")
        time.sleep(0.3)
    lines = out.getvalue().splitlines()
    shown = [x for x in lines if x.startswith("progress:")]
    assert any("full 0-0: 500/1,000 transitions, median 12 steps, 0/1 solved" in x for x in shown), lines
    assert any("s left" in x for x in shown)  # a task halfway: an estimate of the time left
    assert "[1/2] first done" in lines
    # an unchanged state is not repeated within the heartbeat
    assert len([x for x in shown if "500/1,000" in x]) == 1
    assert not (tmp_path / "p" / "0.json").exists()


def test_reporter_quiet_prints_nothing(tmp_path):
    out = io.StringIO()
    with pg.Reporter(tmp_path / "p", total=1, console=Console(file=out), quiet=True) as rep:
        pg.TaskProgress(rep.path("0"), "full", (0, 0), 1000, 1)("point", {"transitions": 10})
        rep.task_done("0", "done")
    assert out.getvalue() == ""


def _reproduce(tmp_path):
    env = dict(os.environ, MPEN_PROGRESS_SECONDS="0.05", COLUMNS="200")
    err = tmp_path / "stderr.txt"
    # a curve point every 100 transitions: 20 per task, so that on a fast, idle machine some of them are
    # still there when the reporter (every 0.05 s) looks (with 3 points a task could finish between looks)
    many_points = ["--set", "protocol.replan_every=100"]
    with open(err, "w") as f:  # stderr is a file, not a terminal
        subprocess.run(
            [sys.executable, "-m", "mpen.cli", *TINY_RUN, *many_points, "--out", str(tmp_path / "run")],
            stderr=f, stdout=subprocess.DEVNULL, env=env, check=True, timeout=300,
        )  # fmt: skip
    return err.read_text().splitlines()


def test_reproduce_writes_progress_lines_when_stderr_is_a_file(tmp_path):
    lines = _reproduce(tmp_path)
    shown = [x for x in lines if x.startswith("progress: ")]
    assert shown, lines
    assert any("full " in x and "/3,000 transitions" in x for x in shown), shown  # a curve point of a task
    assert any(x.startswith("[2/2] run: full seeds-1-1 done") for x in lines), lines


def test_run_quiet_shows_no_progress(tmp_path, monkeypatch):
    import dataclasses

    from conftest import TINY

    from mpen.experiments import runner

    monkeypatch.setenv("MPEN_PROGRESS_SECONDS", "0.05")
    cfg = dataclasses.replace(TINY, conditions=("full",), trials=2)
    for quiet in (True, False):
        out = io.StringIO()
        console = Console(file=out, width=200)
        out_dir = tmp_path / str(quiet)
        runner.run(cfg, out_dir, workers=1, chunk=1, console=console, quiet=quiet, summary=False)
        lines = out.getvalue().splitlines()
        assert bool([x for x in lines if x.startswith("[")]) is not quiet, lines
        assert (out_dir / "results.json").exists()


def test_simulate_and_other_steps_show_progress_lines_when_stderr_is_not_a_terminal(tmp_path, monkeypatch):
    from conftest import invoke

    monkeypatch.setenv("MPEN_PROGRESS_SECONDS", "0.05")
    res = invoke("simulate", "--episodes", "40", "--max-steps", "50", "--out", tmp_path / "log.csv")
    assert res.exit_code == 0, res.stderr
    lines = res.stderr.splitlines()
    assert "mpen: simulating: episode 40 of 40 (100 %)" in lines[-2], lines
    assert lines[-1].endswith(f"episodes in {tmp_path / 'log.csv'}")
