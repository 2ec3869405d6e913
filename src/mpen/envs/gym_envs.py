"""Gymnasium wrapper around the float64 NumPy cart-pole (three actions, optional partial observation)."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import logger, spaces

from mpen.envs import distractors as dist
from mpen.envs.cartpole import DEFAULT_PARAMS, N_ACTIONS, PARTIAL_INDICES, STATE_DIM, VIEWS, step_numpy


class CartPoleEnv(gymnasium.Env[np.ndarray, np.int64]):
    """Cart-pole with actions 0 = left, 1 = no force, 2 = right; reward -1 on failure, else 0.

    ``observation="full"`` gives (x, x_dot, theta, theta_dot); ``"partial"`` drops theta_dot.
    ``info["state"]`` always holds a float64 copy of the true 4-D state. No time limit of its own.

    ``distractors=D`` appends D irrelevant observables (:mod:`mpen.envs.distractors`, NumPy twin) that
    neither see the actions nor change the reward. They draw from their own generator (seeded from the
    ``reset`` seed) and keep running across episodes; a ``reset`` with a seed restarts them.
    """

    metadata = {"render_modes": [], "render_fps": 50}  # noqa: RUF012  (gymnasium convention)

    def __init__(
        self, observation: str = "full", render_mode: str | None = None, distractors: int = 0
    ) -> None:
        if observation not in VIEWS:
            raise ValueError(f"unknown observation {observation!r}, expected one of {VIEWS}")
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported (only None)")
        self.observation = observation
        self.render_mode = render_mode
        self.params = DEFAULT_PARAMS
        self._indices = np.arange(STATE_DIM) if observation == "full" else np.asarray(PARTIAL_INDICES)
        p = self.params
        high = np.array([p.x_threshold * 2, np.inf, p.theta_threshold * 2, np.inf], dtype=np.float32)
        high = high[self._indices]
        self.distractor_params = dist.make_params(distractors)  # validates distractors
        self.distractors = int(distractors)
        high = np.r_[high, np.full(self.distractors, np.inf, np.float32)]
        self._d_rng: np.random.Generator | None = None
        self._d_state: dict | None = None
        self.action_space = spaces.Discrete(N_ACTIONS)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.state: np.ndarray | None = None
        self._steps_beyond_terminated: int | None = None

    def _obs(self) -> np.ndarray:
        assert self.state is not None
        obs = self.state[self._indices]
        if self.distractors:
            assert self._d_state is not None
            obs = np.r_[obs, dist.observe(self._d_state)]
        return obs.astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Draw each state entry uniformly in [-reset_bound, reset_bound] from ``self.np_random``."""
        super().reset(seed=seed)
        b = self.params.reset_bound
        self.state = self.np_random.uniform(low=-b, high=b, size=(STATE_DIM,))
        if self.distractors and (seed is not None or self._d_rng is None):
            d_seed = seed if seed is not None else int(self.np_random.integers(2**63))
            self._d_rng = np.random.default_rng([d_seed, 0x5D157])
            self._d_state = dist.reset_numpy(self._d_rng, self.distractor_params)
        self._steps_beyond_terminated = None
        return self._obs(), {"state": self.state.copy()}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance one tau; stepping after termination only warns, as in gymnasium."""
        if not self.action_space.contains(action):
            raise ValueError(f"{action!r} ({type(action)}) is not a valid action in {self.action_space}")
        if self.state is None:
            raise RuntimeError("Call reset() before step().")
        self.state, reward, terminated = step_numpy(self.state, int(action), self.params)
        if self.distractors:
            assert self._d_rng is not None and self._d_state is not None
            self._d_state = dist.step_numpy(self._d_state, self._d_rng, self.distractor_params)
        if self._steps_beyond_terminated is not None:  # a previous step already returned terminated
            if self._steps_beyond_terminated == 0:
                logger.warn(
                    "You are calling 'step()' even though this environment has already returned "
                    "terminated = True. You should always call 'reset()' once you receive "
                    "'terminated = True' -- any further steps are undefined behavior."
                )
            self._steps_beyond_terminated += 1
        elif terminated:
            self._steps_beyond_terminated = 0
        return self._obs(), reward, terminated, False, {"state": self.state.copy()}

    def render(self) -> None:
        """No rendering (only ``render_mode=None`` is supported)."""
        return None
