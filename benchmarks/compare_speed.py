"""Wall time of `mpen` commands with an earlier version of the code and with this one, side by side.

    git worktree add /tmp/before <commit>
    python benchmarks/compare_speed.py --before /tmp/before/src --out runs/speed-compare \
        "reproduce --quick" "reproduce --trials 25"

For each command (the arguments of `mpen`, without --out): the earlier code (its ``src`` first on the
path), then this code with an empty compilation cache (cold: only the tasks of the run share it), then
this code again with the cache the cold run left (warm, as a second run of the same settings). Every run
writes into its own folder under ``--out``; the three outputs are compared with check_same.py (results
equal apart from wall times and provenance). Writes ``speed.json`` and ``speed.md`` (a table) there, with
the load average before and after each run: on a shared machine the times are upper bounds.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from check_same import compare as compare_trees  # noqa: E402


def run_once(args: list[str], out: Path, env: dict) -> dict:
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "mpen.cli", *args, "--out", str(out)],
        env=env,
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=open(out.with_suffix(".log"), "w"),  # noqa: SIM115 (closed with the process)
    )
    return {"seconds": time.perf_counter() - t0, "load_before": load, "load_after": os.getloadavg()[0]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--before", required=True, type=Path, help="the earlier code's src folder")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--no-warm", action="store_true", help="leave out the warm-cache run")
    p.add_argument("commands", nargs="+", help="mpen arguments, one string per command")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    base = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "MPEN_JAX_CACHE"))}
    rows = []
    for n, command in enumerate(args.commands):
        words = shlex.split(command)
        cache = args.out / f"cmd{n}-cache"
        variants = {
            "before": base | {"PYTHONPATH": str(args.before.resolve())},
            "after, cold cache": base | {"MPEN_JAX_CACHE": str(cache)},
            "after, warm cache": base | {"MPEN_JAX_CACHE": str(cache)},
        }
        if args.no_warm:
            del variants["after, warm cache"]
        row: dict = {"command": f"mpen {command}"}
        outs = {}
        for name, env in variants.items():
            out = args.out / f"cmd{n}-{name.split(',')[0]}{'-warm' if 'warm' in name else ''}"
            print(f"compare_speed: {name}: mpen {command}", file=sys.stderr, flush=True)
            row[name] = run_once(words, out, env)
            outs[name] = out
        problems = compare_trees(outs["before"], outs["after, cold cache"])
        if "after, warm cache" in outs:
            problems += compare_trees(outs["after, cold cache"], outs["after, warm cache"])
        row["same_results"] = not problems
        row["differences"] = problems[:10]
        rows.append(row)
        write(args.out, rows)


def write(out: Path, rows: list[dict]) -> None:
    doc = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count()}, "rows": rows}
    (out / "speed.json").write_text(json.dumps(doc, indent=1))
    lines = [
        "| command | before | after, cold cache | after, warm cache | same results |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        cells = [
            f"{r[k]['seconds']:.0f} s (load {r[k]['load_before']:.1f}-{r[k]['load_after']:.1f})"
            if k in r
            else "-"
            for k in ("before", "after, cold cache", "after, warm cache")
        ]
        lines.append(f"| `{r['command']}` | {' | '.join(cells)} | {'yes' if r['same_results'] else 'NO'} |")
    (out / "speed.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
