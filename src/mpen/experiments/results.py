"""Results files of `mpen reproduce`: results.json, curves.csv, figure.png, state_r2.png (what the networks'
states know) and the summary table.

The summary and the figure count transitions on one of two axes (``axis``): "transitions", the online
transitions of the protocol (the paper's axis), or "transitions_total", every plant transition including a
network's own training data (curve points carry both; older results files only the first).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from mpen.deploy.files import write_atomically

LATE_POINTS = 10  # curve points averaged for the less noisy "late" statistics
AXES = ("transitions", "transitions_total")
AXIS_LABELS = {
    "transitions": "transitions (plant interactions so far)",
    "transitions_total": "transitions in all (plant interactions so far, the networks' own data included)",
}
STATE_NAMES = ("x", "x_dot", "theta", "theta_dot")


def point_count(point: dict, axis: str = "transitions") -> int:
    """A curve point's transitions on ``axis`` (a point without ``transitions_total`` counts its online
    transitions)."""
    return point.get(axis, point["transitions"])


def solved_at(trial: dict, axis: str = "transitions") -> int | None:
    """When a trial was first solved, on ``axis`` (None: never)."""
    at = trial["solved_at"]
    if at is None or axis == "transitions":
        return at
    return next((point_count(p, axis) for p in trial["curve"] if p["transitions"] == at), at)


def late(trial: dict, key: str = "balanced_mean") -> float:
    """A trial's mean of ``key`` over its last LATE_POINTS curve points (its "late" value)."""
    return float(np.mean([p[key] for p in trial["curve"][-LATE_POINTS:]]))


def summary_rows(doc: dict, cap: int, axis: str = "transitions") -> list[dict]:
    """Per condition: fraction of trials solved, median transitions to solve (on ``axis``), final balanced
    steps, and the late balanced steps (each trial's mean over its last LATE_POINTS curve points; less noisy
    than the final point alone); whether trials are still solved at their last point, and ``kept_solved``:
    over the solved trials, the mean share of curve points from the first solved one on that are still
    solved; ``before_online``: the plant transitions per trial before the online protocol (a network's
    training data, ``protocol.prior``'s shared rows), the most of any trial."""
    rows = []
    for name, cond in doc["conditions"].items():
        trials = cond["trials"]
        solved = [solved_at(t, axis) for t in trials]
        at = np.array([np.inf if s is None else s for s in solved], dtype=float)
        final = np.array([t["curve"][-1]["balanced_mean"] for t in trials])
        final_runs = np.concatenate([[t["curve"][-1]["solved_runs"]] for t in trials])
        late_steps = np.array([late(t) for t in trials])
        late_runs = np.array([late(t, "solved_runs") for t in trials])
        med = float(np.median(at)) if len(at) else np.inf
        end_solved = [t["curve"][-1]["balanced_min"] >= cap for t in trials]
        kept = [_kept_solved(t["curve"], cap) for t in trials if t["solved_at"] is not None]
        rows.append(
            {
                "condition": name,
                "trials": len(trials),
                "solved_fraction": float(np.mean(np.isfinite(at))) if len(at) else 0.0,
                "median_transitions_to_solve": None if not np.isfinite(med) else med,
                "final_balanced_mean": float(final.mean()),
                "final_balanced_median": float(np.median(final)),
                "final_runs_at_cap": float(final_runs.mean()),
                "late_balanced_mean": float(late_steps.mean()),
                "late_balanced_median": float(np.median(late_steps)),
                "late_runs_at_cap": float(late_runs.mean()),
                "final_solved_fraction": float(np.mean(end_solved)) if trials else 0.0,
                "kept_solved": float(np.mean(kept)) if kept else None,
                "before_online": max((_before_online(t) for t in trials), default=0),
                "cap": cap,
                "axis": axis,
            }
        )
    return rows


def _before_online(trial: dict) -> int:
    first = trial["curve"][0] if trial["curve"] else {}
    return int(first.get("transitions_total", first.get("transitions", 0)) - first.get("transitions", 0))


def _kept_solved(curve: list[dict], cap: int) -> float:
    """Share of the curve points from the first solved one on that are still solved (1.0 = never lost)."""
    flags = [p["balanced_min"] >= cap for p in curve]
    first = flags.index(True)
    return float(np.mean(flags[first:]))


def curves_csv(doc: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    keys = ["transitions", "balanced_mean", "balanced_min", "balanced_median", "solved_runs"]
    w.writerow(["condition", "trial", "seed", *keys, "transitions_total"])
    for name, cond in doc["conditions"].items():
        for i, trial in enumerate(cond["trials"]):
            for point in trial["curve"]:
                w.writerow([name, i, trial["seed"], *(point[k] for k in keys), point_count(point, AXES[1])])
    return buf.getvalue()


def curve_label(name: str, trials: int, before: int, axis: str) -> str:
    """A condition's legend entry: its name, the trials averaged, and on the online axis the transitions it
    had before the online protocol (which that axis does not show)."""
    extra = f"; {before:,} transitions before the online ones" if before and axis == "transitions" else ""
    return f"{name} (mean of {trials}{extra})"


def figure_png(doc: dict, cap: int, axis: str = "transitions") -> bytes:
    """Balanced steps (log scale) against transitions (on ``axis``): mean over trials with an interquartile
    band; on "transitions_total" a dashed line where the online protocol starts, on "transitions" the
    legend says how many transitions a condition had before the online ones."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    starts = set()
    for name, cond in doc["conditions"].items():
        x = np.array([point_count(p, axis) for p in cond["trials"][0]["curve"]])
        y = np.array([[p["balanced_mean"] for p in t["curve"]] for t in cond["trials"]])
        lo, hi = np.percentile(y, [25, 75], axis=0)
        before = max((_before_online(t) for t in cond["trials"]), default=0)
        (line,) = ax.plot(x, y.mean(0), label=curve_label(name, len(y), before, axis), lw=2)
        ax.fill_between(x, np.maximum(lo, 1), np.maximum(hi, 1), color=line.get_color(), alpha=0.2)
        if before and axis == "transitions_total":
            starts.add(before)
    for i, at in enumerate(sorted(starts)):  # where the online protocol starts on the all-transitions axis
        ax.axvline(at, color="0.4", ls="--", lw=0.8, label="online protocol starts" if i == 0 else None)
    ax.axhline(cap, color="k", ls=":", lw=1, label=f"solved ({cap:,} steps)")
    ax.set_yscale("log")
    ax.set_ylim(10, cap * 2)
    ax.set_xlabel(AXIS_LABELS[axis])
    ax.set_ylabel("balanced steps (greedy policy)")
    ax.set_title("Cart-pole, greedy evaluation (band: trials' interquartile range)")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def state_r2_medians(cond: dict) -> dict[str, dict[str, np.ndarray]]:
    """{"transitions_total": (K,), "linear": {name: (K,)}, "nonlinear": {...}}: per distinct count the
    median over the trials that have a diagnostics entry there (trials' entries under "mpen"."state_r2")."""
    entries = [e for t in cond["trials"] for e in t.get("mpen", {}).get("state_r2", [])]
    at = np.array(sorted({e["transitions_total"] for e in entries}))
    out: dict = {"transitions_total": at}
    for kind in ("linear", "nonlinear"):
        out[kind] = {
            n: np.array([np.median([e[kind][n] for e in entries if e["transitions_total"] == a]) for a in at])
            for n in STATE_NAMES
        }
    return out


def state_r2_png(doc: dict) -> bytes | None:
    """R^2 of the read-outs of the true x, x_dot, theta, theta_dot from each network condition's state
    against transitions in all (median over trials; linear dashed, k-nearest-neighbour solid); None when no
    condition recorded any."""
    conds = {
        n: c
        for n, c in doc["conditions"].items()
        if any(t.get("mpen", {}).get("state_r2") for t in c["trials"])
    }
    if not conds:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(13, 3.6), dpi=110, sharey=True)
    for k, (name, cond) in enumerate(conds.items()):
        med = state_r2_medians(cond)
        color = f"C{k}"
        for ax, var in zip(axes, STATE_NAMES, strict=True):
            x = med["transitions_total"]
            ax.plot(x, med["nonlinear"][var], color=color, lw=2, marker="o", ms=3, label=f"{name} kNN")
            ax.plot(x, med["linear"][var], color=color, lw=1.5, ls="--", label=f"{name} linear")
    for ax, var in zip(axes, STATE_NAMES, strict=True):
        ax.set_title(f"R^2 of {var}")
        ax.set_xlabel("transitions in all")
        ax.set_ylim(-0.5, 1.02)
        ax.axhline(0.9, color="k", ls=":", lw=0.8)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("held-out R^2 (median over trials)")
    axes[0].legend(fontsize=7, loc="lower left")
    fig.suptitle("What the state knows: read-outs of the true state on the agent's latest data", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def write_all(out: Path, doc: dict, cap: int, axis: str = "transitions") -> list[dict]:
    """Write results.json, curves.csv, summary.json, figure.png and (when a network condition recorded state
    diagnostics) state_r2.png under ``out``; returns the summary."""
    rows = summary_rows(doc, cap, axis)
    write_atomically(out / "results.json", json.dumps(doc, indent=1))
    write_atomically(out / "curves.csv", curves_csv(doc))
    write_atomically(out / "summary.json", json.dumps(rows, indent=1))
    write_atomically(out / "figure.png", figure_png(doc, cap, axis))
    r2 = state_r2_png(doc)
    if r2 is not None:
        write_atomically(out / "state_r2.png", r2)
    else:
        (out / "state_r2.png").unlink(missing_ok=True)
    return rows


def print_summary(rows: list[dict], wall: dict, console) -> None:
    """The summary rows as a table on a rich ``console``, its caption the transitions each condition had
    before the online protocol and whether the counts include them."""
    from rich.table import Table

    axis = rows[0]["axis"] if rows else "transitions"
    before = ", ".join(f"{r['condition']} {r.get('before_online', 0):,}" for r in rows)
    counted = "counted" if axis == "transitions_total" else "not counted"
    table = Table(
        title="Summary (per condition over trials)",
        caption=f"transitions per trial before the online protocol ({counted} above): {before}",
    )
    for col in (
        "condition",
        "trials solved",
        "median transitions to solve",
        "final mean balanced",
        "final median balanced",
        "final runs at cap",
        "wall s",
    ):
        table.add_column(col, justify="right")
    for r in rows:
        med = r["median_transitions_to_solve"]
        table.add_row(
            r["condition"],
            f"{r['solved_fraction']:.0%} of {r['trials']}",
            "not reached" if med is None else f"{med:,.0f}",
            f"{r['final_balanced_mean']:,.0f}",
            f"{r['final_balanced_median']:,.0f}",
            f"{r['final_runs_at_cap']:.0%}",
            f"{wall[r['condition']]:.0f}",
        )
    console.print(table)
