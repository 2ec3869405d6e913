"""A plant of your own for mpen: two coupled tanks, of which only the first can be seen.

A pump fills tank 1 (off, half or full flow); tank 1 drains into tank 2, tank 2 drains away. The task is to
hold tank 2's level at ``setpoint``, but only tank 1's level is measured (with noise), beside an ambient
temperature that has nothing to do with the tanks (a distractor). The state that matters, tank 2's level,
has to be recalled from the history of tank 1 and the pump, which is what the MPEN is for.

Importing this module registers ``TwoTanks-v0`` with gymnasium, so every mpen command that takes an
environment id runs on it (the ``module:id`` form imports the module first)::

    PYTHONPATH=examples scripts/mpen learn --env two_tanks:TwoTanks-v0 --out runs/tanks

``observation_names`` names the columns of the log and of the deployed policy's inputs.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

FLOWS = (0.0, 0.25, 0.5)  # the pump's flow per action: off, half, full (half holds the set-point)


class TwoTanks(gymnasium.Env[np.ndarray, np.int64]):
    """Two tanks in series; observed: tank 1's level (noisy) and an unrelated ambient temperature."""

    observation_names = ("h1", "ambient")

    def __init__(self, setpoint: float = 0.5, noise: float = 0.01, max_steps: int = 200) -> None:
        self.setpoint, self.noise, self.max_steps = setpoint, noise, max_steps
        self.action_space = spaces.Discrete(len(FLOWS))
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
        self.levels = np.zeros(2)
        self.ambient, self.steps = 0.0, 0

    def _observe(self) -> np.ndarray:
        h1 = self.levels[0] + self.noise * self.np_random.standard_normal()
        return np.array([h1, self.ambient], np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.levels = self.np_random.uniform(0.0, 1.0, 2)
        self.ambient, self.steps = float(self.np_random.normal(20.0, 2.0)), 0
        return self._observe(), {}

    def step(self, action: Any):
        if not self.action_space.contains(action):
            raise ValueError(f"{action!r} is not an action of {self.action_space}")
        h1, h2 = self.levels
        out1, out2 = 0.5 * h1, 0.5 * h2  # each tank drains in proportion to its level
        self.levels = np.clip([h1 + 0.1 * (FLOWS[int(action)] - out1), h2 + 0.1 * (out1 - out2)], 0.0, None)
        self.ambient += 0.1 * self.np_random.standard_normal()
        self.steps += 1
        reward = -float((self.levels[1] - self.setpoint) ** 2)
        return self._observe(), reward, False, self.steps >= self.max_steps, {}


if "TwoTanks-v0" not in gymnasium.registry:
    gymnasium.register(id="TwoTanks-v0", entry_point=TwoTanks)
