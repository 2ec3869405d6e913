"""JAX's persistent compilation cache for the `mpen` commands.

Every `mpen` command, and every worker process of `mpen reproduce`, keeps the XLA programs it compiles in
one folder and loads them from there the next time the same program (same shapes, settings, JAX version
and machine) is needed, instead of compiling it again: the tasks of one run compile the same programs,
and so do runs of the same settings. A loaded program is the machine code the compiler made, so results
do not change; only the time to get there does.

The folder is ``MPEN_JAX_CACHE`` if set (``off`` turns the cache off), else ``JAX_COMPILATION_CACHE_DIR``
if set, else ``$XDG_CACHE_HOME/mpen/jax`` (``~/.cache/mpen/jax``). It is not trimmed (JAX's size cap keeps
a file of access times per program, which processes sharing the folder race on): a few MB per set of
settings; delete the folder to empty it.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ENV = "MPEN_JAX_CACHE"
OFF = ("off", "0", "false", "no", "")
MIN_COMPILE_SECONDS = 0.2  # programs that compile faster than this are not worth a file


def cache_dir() -> Path | None:
    """The folder of the cache, or None when it is off (see the module docstring)."""
    own = os.environ.get(ENV)
    if own is not None:
        return None if own.strip().lower() in OFF else Path(own).expanduser()
    jax_dir = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if jax_dir:
        return Path(jax_dir).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mpen" / "jax"


def enable() -> Path | None:
    """Turn the cache on for this process and the processes it starts; returns its folder, or None when it
    is off or the folder cannot be made (then everything compiles as without it)."""
    folder = cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(folder, os.W_OK | os.X_OK):
        return None
    settings = {
        "JAX_COMPILATION_CACHE_DIR": str(folder),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": str(MIN_COMPILE_SECONDS),
    }
    for key, value in settings.items():  # spawned workers read them when they import JAX
        if key == "JAX_COMPILATION_CACHE_DIR" or key not in os.environ:
            os.environ[key] = value
    if "jax" in sys.modules:  # this process imported JAX already: its settings were read then
        import jax

        jax.config.update("jax_compilation_cache_dir", str(folder))
        jax.config.update(
            "jax_persistent_cache_min_compile_time_secs",
            float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
        )
    return folder
