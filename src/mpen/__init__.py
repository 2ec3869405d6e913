"""mpen: Markov Decision Process Extraction Networks for data-efficient RL on partially observable plants."""

from __future__ import annotations

from typing import Any

from mpen.registration import register_envs
from mpen.version import __version__

register_envs()


def __getattr__(name: str) -> Any:
    """``mpen.load_policy``, imported on first use."""
    if name == "load_policy":
        from mpen.deploy.policy import load_policy

        return load_policy
    raise AttributeError(f"module 'mpen' has no attribute {name!r}")


__all__ = ["__version__", "load_policy"]
