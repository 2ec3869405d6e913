"""Every study and benchmark script loads: its imports resolve (a helper module renamed or moved breaks a
script that no other test runs). Scripts of the peers' own environments (d3rlpy, torch, Stable-Baselines3)
are checked only where those are installed."""

from __future__ import annotations

import importlib.util

import pytest
from conftest import ROOT, load_script

PEER_IMPORTS = ("d3rlpy", "torch", "stable_baselines3", "sb3_contrib")
SCRIPTS = sorted(
    str(p.relative_to(ROOT))
    for folder in ("studies", "benchmarks")
    for p in (ROOT / folder).rglob("*.py")
    if "results" not in p.parts
)


def peers_needed(path: str) -> list[str]:
    text = (ROOT / path).read_text()
    return [m for m in PEER_IMPORTS if f"import {m}" in text or f"from {m}" in text]


@pytest.mark.parametrize("path", SCRIPTS)
def test_the_script_loads(path):
    missing = [m for m in peers_needed(path) if importlib.util.find_spec(m) is None]
    if missing:
        pytest.skip(f"needs {', '.join(missing)} (its own virtual environment)")
    module = load_script(path)
    assert module.__file__ == str(ROOT / path)
