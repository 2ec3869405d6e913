"""gymnasium registration of mpen's environments, by entry point only: importing this loads neither the
simulator nor JAX, so ``import mpen`` stays light enough for a controller that only runs a policy."""

from __future__ import annotations

ENV_IDS = {"mpen/CartPole-v0": "full", "mpen/CartPolePO-v0": "partial"}


def register_envs() -> None:
    """Register ``mpen/CartPole-v0`` (full) and ``mpen/CartPolePO-v0`` (partial); idempotent."""
    try:
        import gymnasium
    except ImportError:  # a controller that only runs a policy
        return
    for env_id, observation in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id, entry_point="mpen.envs.gym_envs:CartPoleEnv", kwargs={"observation": observation}
            )
