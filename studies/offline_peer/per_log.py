"""A study script once per log in fresh processes, a few at a time: the logs are independent (each writes
only its own cells), so two cores can work on two logs at once without changing what either computes."""

from __future__ import annotations

import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def without(argv: list[str], *options: str) -> list[str]:
    """``argv`` without ``options`` and their values (``--opt value`` or ``--opt=value``)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in options:
            skip = True
        elif not any(a.startswith(f"{o}=") for o in options):
            out.append(a)
    return out


def run_per_log(script: Path, argv: list[str], per_log: list[list[str]], workers: int) -> None:
    """``python SCRIPT ARGV EXTRA`` for each EXTRA of ``per_log`` (the options that pick one log),
    ``workers`` at a time; stop with the first that fails."""

    def one(extra: list[str]) -> tuple[list[str], int]:
        return extra, subprocess.run([sys.executable, str(script), *argv, *extra]).returncode

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        for extra, code in pool.map(one, per_log):
            if code != 0:
                raise SystemExit(f"{script.name} {' '.join(extra)} exited {code}")
