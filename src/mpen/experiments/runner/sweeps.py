"""The one sweep tool: many runs of one base configuration, each point a set of ``--set`` overrides, all of
their tasks on one executor (:func:`run_points`), and one table across them (``sweep.csv``, ``sweep.md``,
``sweep.json``). Points come from a grid (``--grid KEY=V1,V2``, a sweep file; :func:`sweep`) or are named
variants (``studies/tools/study.py``)."""

from __future__ import annotations

import csv
import io
import itertools
import json
import re
from pathlib import Path
from typing import Any

from mpen.deploy.files import write_atomically
from mpen.experiments.runner.driver import run_many


def parse_grid(items: list[str]) -> dict[str, list[str]]:
    """``KEY=v1,v2`` items -> {key: [values]} (keys as in ``--set``)."""
    grid: dict[str, list[str]] = {}
    for item in items:
        key, eq, values = item.partition("=")
        key = key.strip()
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not eq or not key or not vals:
            raise ValueError(f"--grid expects KEY=V1,V2,..., got {item!r}")
        if key in grid:
            raise ValueError(f"--grid {key} given twice")
        grid[key] = vals
    return grid


def _as_setting(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list | tuple):
        return ",".join(_as_setting(x) for x in v)
    return str(v)


def load_sweep(path: Path) -> tuple[dict[str, list[str]], dict[str, str]]:
    """A sweep file (TOML or JSON): ``grid`` (key -> list of values) and optional ``set`` (key -> value).

    A list value of a tuple setting (e.g. ``conditions``) is one value: give the grid a list of lists."""
    path = Path(path)
    try:
        if path.suffix == ".toml":
            import tomllib

            doc = tomllib.loads(path.read_text())
        elif path.suffix == ".json":
            doc = json.loads(path.read_text())
        else:
            raise ValueError(f"sweep file {path} must end in .toml or .json")
    except FileNotFoundError:
        raise ValueError(f"sweep file {path} not found") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ValueError(f"sweep file {path}: {' '.join(str(e).split())}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("grid"), dict) or not doc["grid"]:
        raise ValueError(f"sweep file {path} needs a non-empty 'grid' table of KEY = [values]")
    extra = set(doc) - {"grid", "set"}
    if extra:
        raise ValueError(f"sweep file {path}: unknown section(s) {', '.join(sorted(extra))} (use grid, set)")
    grid = {}
    for k, vals in doc["grid"].items():
        if not isinstance(vals, list) or not vals:
            raise ValueError(f"sweep file {path}: grid.{k} must be a non-empty list")
        grid[k] = [_as_setting(v) for v in vals]
    sets = {k: _as_setting(v) for k, v in (doc.get("set") or {}).items()}
    return grid, sets


def grid_points(grid: dict[str, list[str]]) -> list[dict[str, str]]:
    keys = list(grid)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(grid[k] for k in keys))]


def point_name(point: dict[str, str]) -> str:
    """A directory name for one grid point, e.g. ``table.gamma=0.99_mpen.network.hidden_dim=24``."""
    text = "_".join(f"{k}={v}" for k, v in point.items())
    return re.sub(r"[^A-Za-z0-9._=+,-]", "-", text)[:200]


def point_configs(
    base, points: dict[str, dict[str, str]], check=None
) -> list[tuple[str, dict[str, str], Any]]:
    """Every point's (name, overrides, configuration); ``check(cfg)`` validates each."""
    from mpen.experiments.config import override

    out = []
    for name, point in points.items():
        cfg = base
        for k, v in point.items():
            cfg = override(cfg, k, v)
        if check is not None:
            check(cfg)
        out.append((name, point, cfg))
    return out


def sweep_configs(base, grid: dict[str, list[str]], check=None) -> list[tuple[dict[str, str], Any]]:
    """Every grid point's configuration (``check(cfg)`` validates each)."""
    return [(p, cfg) for _, p, cfg in point_configs(base, grid_named(grid), check)]


def grid_named(grid: dict[str, list[str]]) -> dict[str, dict[str, str]]:
    """The grid's points by directory name."""
    points = grid_points(grid)
    names = [point_name(p) for p in points]
    if len(set(names)) != len(names):
        raise ValueError("two grid points map to the same directory name; change the values")
    return dict(zip(names, points, strict=True))


SWEEP_COLUMNS = (
    ("trials", "trials", "{:d}"),
    ("solved_fraction", "solved", "{:.0%}"),
    ("median_transitions_to_solve", "median transitions to solve", "{:,.0f}"),
    ("final_balanced_mean", "final mean", "{:,.0f}"),
    ("final_balanced_median", "final median", "{:,.0f}"),
    ("late_balanced_mean", "late mean", "{:,.0f}"),
    ("late_balanced_median", "late median", "{:,.0f}"),
    ("late_runs_at_cap", "runs at cap (late)", "{:.1%}"),
)


def sweep_table(rows: list[dict], keys: list[str], named: bool = False) -> tuple[str, str]:
    """The sweep's rows as CSV and as a markdown table (``named``: with the points' names first)."""
    buf = io.StringIO()
    fields = ["run", *keys, "condition", *(c for c, _, _ in SWEEP_COLUMNS), "wall_seconds"]
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    first = ["run"] if named else []
    head = [*first, *keys, "condition", *(h for _, h, _ in SWEEP_COLUMNS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r[k]) for k in (*first, *keys)] + [r["condition"]]
        for col, _, fmt in SWEEP_COLUMNS:
            v = r[col]
            cells.append("not reached" if v is None else fmt.format(v))
        lines.append("| " + " | ".join(cells) + " |")
    return buf.getvalue(), "\n".join(lines) + "\n"


def run_points(
    base,
    points: dict[str, dict[str, str]],
    out: Path,
    check=None,
    *,
    named: bool = True,
    describe: dict | None = None,
    **kw,
) -> list[dict]:
    """Run every point (name -> overrides of ``base``) into ``out/<name>/``, all on one executor (``kw``:
    :func:`run_many`'s options), then write ``sweep.csv``, ``sweep.md`` and ``sweep.json`` under ``out``: one
    row per point and condition, a column per overridden key (empty where a point keeps the base value).
    ``describe`` replaces ``{"points": points}`` at the head of ``sweep.json``."""
    out = Path(out)
    configs = point_configs(base, points, check)
    keys = list(dict.fromkeys(k for p in points.values() for k in p))
    kw.setdefault("summary", False)
    docs = run_many([(cfg, out / name) for name, _, cfg in configs], **kw)
    rows = []
    for (name, point, _), (doc, summary) in zip(configs, docs, strict=True):
        settings = {k: point.get(k, "") for k in keys}
        for r in summary:
            rows.append({"run": name, **settings, **r, "wall_seconds": doc["wall_seconds"][r["condition"]]})
    text_csv, text_md = sweep_table(rows, keys, named)
    write_atomically(out / "sweep.csv", text_csv)
    write_atomically(out / "sweep.md", text_md)
    head = describe if describe is not None else {"points": points}
    write_atomically(out / "sweep.json", json.dumps({**head, "rows": rows}, indent=1))
    return rows


def sweep(base, grid: dict[str, list[str]], out: Path, check=None, **kw) -> list[dict]:
    """Run every grid point into ``out/<point name>/`` (one executor for all), then write ``sweep.csv``,
    ``sweep.md`` and ``sweep.json`` under ``out``: one row per point and condition."""
    return run_points(base, grid_named(grid), out, check, named=False, describe={"grid": grid}, **kw)
