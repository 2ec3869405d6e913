"""A gymnasium wrapper whose observation is the MPEN state, so any gymnasium agent can act on a partially
observable plant through the learned Markov state:

    env = MPENStateWrapper(gymnasium.make("mpen/CartPolePO-v0"), load_model("model/"))
    state, info = env.reset(seed=0)         # info["observation"] holds the plant's own observation

The state s_t summarizes every observation up to z_t and every action up to a_{t-1}, so the wrapper needs
the action applied at each step: it wraps ``reset`` and ``step`` (not a pure ObservationWrapper). The recall
is the NumPy one of the deployable policy (:class:`mpen.deploy.policy.StateFilter`), equal to the JAX recall.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from mpen.deploy.policy import Policy, RecallNet, StateFilter


class MPENStateWrapper(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """Replace the env's observation by the MPEN state (float32, in [-1, 1] as tanh outputs).

    ``model``: an MPENModel, a model directory, or a Policy (its recall is used). The env's actions must be
    the model's action labels (discrete) or action vectors (continuous). ``info["observation"]`` keeps the
    raw observation.
    """

    def __init__(self, env: gymnasium.Env, model: Any):
        gymnasium.utils.RecordConstructorArgs.__init__(self, model=model)
        gymnasium.Wrapper.__init__(self, env)
        if isinstance(model, str | Path):
            from mpen.models.checkpoint import load_model

            model = load_model(model)
        if isinstance(model, Policy):
            self.filter = StateFilter(model.net, model.action_labels, model.obs_names)
        else:
            columns = (model.meta or {}).get("columns") or {}
            self.filter = StateFilter(RecallNet.from_model(model), model.action_labels, columns.get("obs"))
        shape = env.observation_space.shape
        if shape is not None and int(np.prod(shape)) != self.filter.net.obs_dim:
            raise ValueError(
                f"the env's observations have shape {shape}; the model takes {self.filter.net.obs_dim} values"
            )
        s = self.filter.net.state_dim
        self.observation_space = spaces.Box(-1.0, 1.0, (s,), dtype=np.float32)

    def _state(self, obs: Any, action: Any) -> np.ndarray:
        return self.filter.update(np.asarray(obs, np.float64).reshape(-1), action).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.filter.reset()
        return self._state(obs, None), {**info, "observation": obs}

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._state(obs, action), reward, terminated, truncated, {**info, "observation": obs}
