"""mpen: Markov Decision Process Extraction Networks for data-efficient RL on partially observable plants."""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"


def _register_envs() -> None:
    """Register mpen's gymnasium ids by entry point (as :func:`mpen.envs.register_envs` does), so that
    ``import mpen`` loads neither the simulator nor JAX: the deployable policy must run with NumPy alone."""
    try:
        import gymnasium
    except ImportError:  # a controller that only runs a policy
        return
    for env_id, observation in (("mpen/CartPole-v0", "full"), ("mpen/CartPolePO-v0", "partial")):
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id, entry_point="mpen.envs.gym_envs:CartPoleEnv", kwargs={"observation": observation}
            )


_register_envs()


def __getattr__(name: str) -> Any:
    """``mpen.load_policy``, imported on first use."""
    if name == "load_policy":
        from mpen.policy import load_policy

        return load_policy
    raise AttributeError(f"module 'mpen' has no attribute {name!r}")


__all__ = ["__version__", "load_policy"]
