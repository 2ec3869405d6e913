"""mpen: Markov Decision Process Extraction Networks for data-efficient RL on partially observable plants."""

from mpen.envs import register_envs

__version__ = "0.1.0"

register_envs()

__all__ = ["__version__"]
