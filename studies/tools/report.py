"""Result tables for the docs, generated from a run's own files instead of pasted by hand.

    # print the markdown table of a run directory
    python studies/tools/report.py table RUN_DIR
    python studies/tools/report.py save RUN_DIR NAME [--results DIR]  # write DIR/NAME.json (docs/results)
    python studies/tools/report.py refresh docs/paper-reproduction.md  # its tables from docs/results
    python studies/tools/report.py refresh studies/closed_loop/README.md  # from studies/closed_loop/results

A run directory (`mpen reproduce --out DIR`, or one point of a sweep) holds ``run.json`` (configuration and
provenance: command, commit, packages, devices) and ``summary.json`` (one row per condition); wall times
come from ``results.json`` when present. ``save`` keeps what a table needs in a small committed file,
``docs/results/NAME.json`` (``rows``, ``config``, ``provenance``, ``command``, ``wall_seconds``), and
``refresh`` replaces every block of a page between

    <!-- table: NAME -->
    ...
    <!-- /table -->

with the table rendered from ``NAME.json`` in the page's own ``results/`` folder (a study keeps its
results beside its page): the rows, then one line with the command, the
seeds and the commit. Blocks without a results file are left as they are (listed on stderr; ``--strict``
makes that an error).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"
FORMAT = "mpen-report"
BLOCK = re.compile(r"(<!-- table: ([A-Za-z0-9_.-]+) -->\n)(.*?)(<!-- /table -->)", re.S)
COLUMNS = (  # (summary row key, header, format)
    ("trials", "trials solved", None),
    ("median_transitions_to_solve", "median transitions to solve", "{:,.0f}"),
    ("final_solved_fraction", "solved at the end", None),
    ("kept_solved", "kept solved", "{:.0%}"),
    ("final_balanced_mean", "final mean", "{:,.0f}"),
    ("final_balanced_median", "final median", "{:,.0f}"),
    ("late_balanced_mean", "late mean", "{:,.0f}"),
    ("late_balanced_median", "late median", "{:,.0f}"),
    ("late_runs_at_cap", "runs at cap (late)", "{:.1%}"),
)


class ReportError(ValueError):
    """A run directory, results file or page that cannot be used (one-line message)."""


def _read(path: Path) -> dict | list:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ReportError(f"{path} not found") from None
    except ValueError as e:
        raise ReportError(f"{path} is not valid JSON ({e})") from None


def collect(run_dir: Path) -> dict:
    """What a table of this run needs, from its files."""
    run_dir = Path(run_dir)
    run = _read(run_dir / "run.json")
    if not isinstance(run, dict) or run.get("format") != "mpen-run":
        raise ReportError(f"{run_dir / 'run.json'} is not an mpen run file")
    rows = _read(run_dir / "summary.json")
    wall = {}
    if (run_dir / "results.json").exists():
        wall = _read(run_dir / "results.json").get("wall_seconds", {})
    prov = run.get("provenance") or {}
    return {
        "format": FORMAT,
        "run": run_dir.name,
        "command": prov.get("command"),
        "config": run["config"],
        "chunk": run.get("chunk"),
        "provenance": prov,
        "rows": rows,
        "wall_seconds": wall,
    }


def _seeds(config: dict) -> str:
    first, n = int(config["seed"]), int(config["trials"])
    return f"seed {first}" if n == 1 else f"seeds {first}-{first + n - 1}"


def _commit(prov: dict) -> str:
    git = prov.get("git")
    if not git:
        return "commit not recorded"
    return f"commit {git['commit'][:10]}" + (" (with uncommitted changes)" if git.get("dirty") else "")


def _cell(row: dict, key: str, fmt: str | None) -> str:
    if key == "trials":
        return f"{round(row['solved_fraction'] * row['trials'])} of {row['trials']}"
    if key == "final_solved_fraction":  # older summaries lack it
        v = row.get(key)
        return "" if v is None else f"{round(v * row['trials'])} of {row['trials']}"
    v = row.get(key)
    if v is None:
        return "" if key == "kept_solved" else "not reached"
    return fmt.format(v)


def render(doc: dict) -> str:
    """The markdown table of a collected run, and one line saying where it came from."""
    wall = doc.get("wall_seconds") or {}
    head = ["condition", *(h for _, h, _ in COLUMNS), *(["wall time"] if wall else [])]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in doc["rows"]:
        cells = [row["condition"], *(_cell(row, k, f) for k, _, f in COLUMNS)]
        if wall:
            cells.append(f"{wall[row['condition']]:,.0f} s" if row["condition"] in wall else "")
        lines.append("| " + " | ".join(cells) + " |")
    prov = doc.get("provenance") or {}
    devices = ", ".join(
        f"{d['backend']} ({', '.join(d['devices'])})" for d in prov.get("jax") or [] if isinstance(d, dict)
    )
    where = [
        f"`{doc['command']}`" if doc.get("command") else "command not recorded",
        _seeds(doc["config"]),
        _commit(prov),
    ]
    if prov.get("mpen"):
        where.append(f"mpen {prov['mpen']}, jax {prov.get('packages', {}).get('jax')}")
    if devices:
        where.append(devices)
    return "\n".join(lines) + "\n\n" + "; ".join(where) + ".\n"


def save(run_dir: Path, name: str, results: Path = RESULTS) -> Path:
    """Write ``results/NAME.json`` from a run directory; returns its path."""
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise ReportError(f"table name {name!r} may hold letters, digits, '.', '_' and '-' only")
    doc = collect(run_dir)
    path = Path(results) / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def refresh(page: Path, results: Path | None = None, strict: bool = False) -> list[str]:
    """Rewrite every table block of ``page`` that has a results file in ``results`` (default: the page's
    own ``results/`` folder); returns the names left as they were."""
    page = Path(page)
    results = page.parent / "results" if results is None else results
    text = page.read_text()
    if text.count("<!-- table: ") != text.count("<!-- /table -->"):
        raise ReportError(f"{page}: every '<!-- table: NAME -->' needs its '<!-- /table -->'")
    missing: list[str] = []

    def fill(m: re.Match) -> str:
        path = Path(results) / f"{m.group(2)}.json"
        if not path.exists():
            missing.append(m.group(2))
            return m.group(0)
        doc = _read(path)
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise ReportError(f"{path} is not a results file of this script")
        return m.group(1) + render(doc) + m.group(4)

    new = BLOCK.sub(fill, text)
    if strict and missing:
        raise ReportError(f"{page}: no results file for {', '.join(missing)} in {results}")
    if new != text:
        page.write_text(new)
    return missing


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("table", help="print a run directory's table")
    t.add_argument("run_dir", type=Path)
    s = sub.add_parser("save", help="write docs/results/NAME.json from a run directory")
    s.add_argument("run_dir", type=Path)
    s.add_argument("name")
    r = sub.add_parser("refresh", help="rewrite the table blocks of docs pages")
    r.add_argument("pages", type=Path, nargs="+")
    r.add_argument("--strict", action="store_true", help="fail on a block without a results file")
    s.add_argument("--results", type=Path, default=RESULTS, help="folder of NAME.json files")
    r.add_argument(
        "--results", type=Path, default=None, help="folder of NAME.json files (the page's results/)"
    )
    args = p.parse_args(argv)
    try:
        if args.cmd == "table":
            print(render(collect(args.run_dir)), end="")
        elif args.cmd == "save":
            print(save(args.run_dir, args.name, args.results))
        else:
            for page in args.pages:
                for name in refresh(page, args.results, args.strict):
                    print(f"{page}: no results file for table {name!r}; left as it was", file=sys.stderr)
    except (ReportError, OSError, KeyError) as e:
        print(f"report: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
