"""The persistent compilation cache of the `mpen` commands: where it lives, how it is turned off, and that a
program compiled once is loaded from it (with the same result) by a fresh process."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mpen import compile_cache


@pytest.fixture
def clean_env(monkeypatch):
    for key in (compile_cache.ENV, "JAX_COMPILATION_CACHE_DIR", "XDG_CACHE_HOME"):
        monkeypatch.delenv(key, raising=False)
    return monkeypatch


def test_cache_dir_order(clean_env, tmp_path):
    clean_env.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.cache_dir() == tmp_path / "xdg" / "mpen" / "jax"
    clean_env.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    assert compile_cache.cache_dir() == tmp_path / "jax"  # a JAX user's own folder wins over the default
    clean_env.setenv(compile_cache.ENV, str(tmp_path / "own"))
    assert compile_cache.cache_dir() == tmp_path / "own"
    for off in ("off", "OFF", "0", ""):
        clean_env.setenv(compile_cache.ENV, off)
        assert compile_cache.cache_dir() is None
        assert compile_cache.enable() is None


def test_unwritable_folder_leaves_the_cache_off(clean_env, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    clean_env.setenv(compile_cache.ENV, str(blocker / "jax"))
    assert compile_cache.enable() is None
    assert "JAX_COMPILATION_CACHE_DIR" not in os.environ


PROGRAM = """
import sys, time
from mpen import compile_cache
compile_cache.enable()
import jax, jax.numpy as jnp
f = jax.jit(lambda x: jnp.tanh(jnp.sin(x) @ x.T).sum(0))
x = jnp.linspace(-1.0, 1.0, 64 * 64).reshape(64, 64)
print(repr(float(f(x)[3])))
"""


def test_a_fresh_process_loads_what_an_earlier_one_compiled(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env |= {compile_cache.ENV: str(tmp_path / "cache"), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}

    def run() -> str:
        return subprocess.run(
            [sys.executable, "-c", PROGRAM], env=env, capture_output=True, text=True, check=True, timeout=120
        ).stdout

    first = run()
    files = sorted(p.name for p in Path(tmp_path / "cache").iterdir())
    assert files, "the first process wrote no compiled program"
    second = run()
    assert second == first  # the loaded program computes exactly what the compiled one did
    assert sorted(p.name for p in Path(tmp_path / "cache").iterdir()) == files  # nothing compiled anew
