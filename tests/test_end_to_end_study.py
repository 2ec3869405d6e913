"""studies/end_to_end/e2e.py: the manual's end-to-end tables from a run's result, and its resumable steps."""

from __future__ import annotations

from conftest import load_script

e2e = load_script("studies/end_to_end/e2e.py")


def row(log, net, seed, planner, steps, r2=0.5):
    return {
        "log": log,
        "network": net,
        "fit_seed": seed,
        "planner": planner,
        "r2": {str(h): (None if h == 25 else r2) for h in e2e.HORIZONS},
        "steps": steps,
        "fit_seconds": 100.0,
        "plan_seconds": 10.0 if planner == "table" else 40.0,
    }


def test_tables_give_the_median_and_the_runs_at_the_cap_per_network_and_method():
    cap = e2e.CAP
    doc = {
        "rows": [
            row("plain", "default", 0, "table", [10, 20, 30]),
            row("plain", "default", 0, "mpc", [cap, cap, 5, 7]),
            row("plain", "recipe", 0, "lqr", [cap, cap, cap], r2=0.9),
            row("d16", "default", 0, "table", [3, 4]),
        ],
        "provenance": {
            "command": "python e2e.py --run R",
            "git": {"commit": "0123456789abcdef"},
            "cpu": "CPU",
        },
        "load_average": {"start": [1.0, 1, 1], "end": [2.5, 2, 2]},
    }
    text = e2e.tables(doc).splitlines()
    plain = text[:4]
    assert plain[0] == "| network (fit seed) | R^2 at horizon 0 / 5 / 10 / 25 | `table` | `mpc` | `lqr` |"
    assert plain[2] == "| default (0) | 0.50 / 0.50 / 0.50 / n/a | 20 (0) | 50,004 (2) |  |"
    assert plain[3] == "| recipe (0) | 0.90 / 0.90 / 0.90 / n/a |  |  | 100,000 (3) |"
    assert "| default (0) | 0.50 / 0.50 / 0.50 / n/a | 4 (0) |" in text  # the median of two runs: 3.5 -> 4
    assert text[-1] == (
        "`python e2e.py --run R`; commit 0123456789; CPU; fits 100-100 s, plans 10-40 s; load average 1.0 "
        "at the start, 2.5 at the end."
    )


def test_a_finished_step_is_kept_and_not_run_again(tmp_path):
    calls = []

    def work(x):
        calls.append(x)
        return {"value": x}

    first = e2e.step(tmp_path, "one", work, 3)
    again = e2e.step(tmp_path, "one", work, 4)
    assert calls == [3] and again == first and first["value"] == 3 and "seconds" in first
