"""Where a result came from, written beside it (``run.json``, a model's ``config.json``, a policy's
``policy.json``, each under the key "provenance"): the command line, mpen's version, the git commit of its
source and whether that tree had changes, the versions of the packages that compute, Python, the CPU (its
floating-point rounding can differ between CPU models, and a trained network with it), and JAX's backend
and devices. Nothing ever reads it back to compute: loading ignores it, old files without it load,
and a run's identity (what resuming compares) leaves it out.

Only the standard library at import; JAX is imported (and its backend started) only when ``jax=True`` is
asked for, so a process that only hands out work, or a controller without JAX, can still record the rest.
"""

from __future__ import annotations

import platform
import shlex
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

from mpen.version import __version__

# what computes a result, as in pyproject.toml's dependencies (jaxlib: the compiled half of jax)
PACKAGES = (
    "jax",
    "jaxlib",
    "optax",
    "numpy",
    "scipy",
    "gymnasium",
    "safetensors",
    "pandas",
    "pyarrow",
    "matplotlib",
    "typer",
    "rich",
)


def package_versions() -> dict[str, str | None]:
    """Installed version of each of :data:`PACKAGES` (None if absent)."""
    out: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _git(args: list[str], cwd: Path) -> str | None:
    try:
        done = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


def git_state(source: Path | None = None) -> dict | None:
    """{"commit", "dirty"} of the git checkout mpen's own source is tracked in, or None (an installed copy
    outside any checkout, or no git)."""
    here = Path(source or Path(__file__).resolve().parent)
    if (
        _git(["ls-files", "--error-unmatch", "__init__.py"], here) is None
    ):  # mpen's files are not tracked here
        return None
    commit = _git(["rev-parse", "HEAD"], here)
    status = _git(["status", "--porcelain"], here)
    if commit is None or status is None:
        return None
    return {"commit": commit.strip(), "dirty": bool(status.strip())}


def jax_devices() -> dict | None:
    """JAX's backend and devices in this process (starts the backend if it is not running), or None."""
    try:
        import jax
    except ImportError:
        return None
    devices = jax.devices()
    kinds = sorted({d.device_kind for d in devices})
    return {"backend": jax.default_backend(), "devices": kinds, "device_count": len(devices)}


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str | None:
    """The CPU's model name (Linux: /proc/cpuinfo; elsewhere what ``platform.processor()`` says), or None."""
    try:
        for line in cpuinfo.read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or None


def command_line(argv: list[str] | None = None) -> str:
    """The command that is running, as one would type it again (``mpen ...`` for the CLI)."""
    argv = list(sys.argv if argv is None else argv)
    first = Path(argv[0]) if argv else Path("python")
    if first.name == "mpen" or first.as_posix().endswith("mpen/cli/__main__.py"):
        head = ["mpen"]
    elif first.suffix == ".py":
        try:
            shown = first.resolve().relative_to(Path.cwd())
        except ValueError:
            shown = first
        head = ["python", shown.as_posix()]
    else:
        head = [first.name]
    return shlex.join([*head, *argv[1:]])


def provenance(jax: bool = True) -> dict[str, Any]:
    """The record (module docstring); ``jax=False`` leaves out the backend and devices."""
    doc: dict[str, Any] = {
        "command": command_line(),
        "mpen": __version__,
        "git": git_state(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "packages": package_versions(),
    }
    if jax:
        doc["jax"] = jax_devices()
    return doc
