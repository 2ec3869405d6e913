"""Gymnasium wrapper around the float64 NumPy cart-pole (three actions, optional partial observation)."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import logger, spaces

from mpen.envs.cartpole import DEFAULT_PARAMS, N_ACTIONS, PARTIAL_INDICES, STATE_DIM, STATE_NAMES, VIEWS
from mpen.envs.distractors import column_names
from mpen.envs.plant import CartPolePlant, NumpyPlant


class CartPoleEnv(gymnasium.Env[np.ndarray, np.int64]):
    """Cart-pole with actions 0 = left, 1 = no force, 2 = right; reward -1 on failure, else 0.

    ``observation="full"`` gives (x, x_dot, theta, theta_dot); ``"partial"`` drops theta_dot.
    ``info["state"]`` always holds a float64 copy of the true 4-D state. No time limit of its own.

    ``render_mode="rgb_array"``: ``render()`` returns a (400, 600, 3) uint8 picture of cart and pole, drawn
    by :func:`render_rgb` in NumPy (no pygame).

    ``distractors=D`` appends D irrelevant observables (:mod:`mpen.envs.distractors`, NumPy twin) that
    neither see the actions nor change the reward. They draw from their own generator (seeded from the
    ``reset`` seed by the plant's seed rule, :mod:`mpen.envs.plant`) and keep running across episodes; a
    ``reset`` with a seed restarts them.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}  # noqa: RUF012  (gymnasium convention)

    def __init__(
        self, observation: str = "full", render_mode: str | None = None, distractors: int = 0
    ) -> None:
        if observation not in VIEWS:
            raise ValueError(f"unknown observation {observation!r}, expected one of {VIEWS}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r} is not supported (None or 'rgb_array')")
        self.observation = observation
        self.render_mode = render_mode
        self.params = DEFAULT_PARAMS
        self._indices = np.arange(STATE_DIM) if observation == "full" else np.asarray(PARTIAL_INDICES)
        self._plant = NumpyPlant(CartPolePlant(observation, distractors), self._indices, self.params)
        self.distractor_params = self._plant.dparams  # validates distractors
        self.distractors = int(distractors)
        p = self.params
        high = np.array([p.x_threshold * 2, np.inf, p.theta_threshold * 2, np.inf], dtype=np.float32)
        high = np.r_[high[self._indices], np.full(self.distractors, np.inf, np.float32)]
        self.action_space = spaces.Discrete(N_ACTIONS)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self._steps_beyond_terminated: int | None = None

    @property
    def observation_names(self) -> list[str]:
        """The observation's entries by name, as `mpen simulate` names its columns: the state's (``x, x_dot,
        theta[, theta_dot]``), then the distractors' (:func:`mpen.envs.distractors.column_names`)."""
        names = [STATE_NAMES[i] for i in self._indices]
        return names + (column_names(self.distractor_params) if self.distractors else [])

    @property
    def state(self) -> np.ndarray | None:
        """The true 4-D cart-pole state (float64)."""
        return self._plant.cart

    @state.setter
    def state(self, value: np.ndarray | None) -> None:
        self._plant.cart = None if value is None else np.asarray(value, dtype=np.float64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Draw each state entry uniformly in [-reset_bound, reset_bound] from ``self.np_random``."""
        super().reset(seed=seed)
        self._plant.reset_cart(self.np_random)
        if self.distractors and (seed is not None or self._plant.d_rng is None):
            self._plant.seed_distractors(seed if seed is not None else int(self.np_random.integers(2**63)))
            self._plant.reset_distractors()
        self._steps_beyond_terminated = None
        return self._plant.observe().astype(np.float32), {"state": self.state.copy()}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance one tau; stepping after termination only warns, as in gymnasium."""
        if not self.action_space.contains(action):
            raise ValueError(f"{action!r} ({type(action)}) is not a valid action in {self.action_space}")
        if self.state is None:
            raise RuntimeError("Call reset() before step().")
        reward, terminated = self._plant.step(int(action))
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
        obs = self._plant.observe().astype(np.float32)
        return obs, reward, terminated, False, {"state": self.state.copy()}

    def render(self) -> np.ndarray | None:
        """The current state as an RGB array (``render_mode="rgb_array"``); None before ``reset`` or without a
        render mode (with gymnasium's warning)."""
        if self.render_mode is None:
            logger.warn("render() called without a render_mode; use render_mode='rgb_array'")
            return None
        if self.state is None:
            return None
        return render_rgb(self.state, self.params.x_threshold, 2 * self.params.length)


SCREEN = (400, 600)  # height, width in pixels
CART_COLOR, POLE_COLOR, AXLE_COLOR, TRACK_COLOR = (0, 0, 0), (202, 152, 101), (129, 132, 203), (0, 0, 0)


def render_rgb(
    state: np.ndarray, x_threshold: float = 2.4, pole_length: float = 1.0, size: tuple[int, int] = SCREEN
) -> np.ndarray:
    """A (H, W, 3) uint8 picture of the cart-pole in ``state`` (x, x_dot, theta, theta_dot), in the layout
    of gymnasium's CartPole: the track spans 2 * 2 * x_threshold metres, theta > 0 leans the pole towards
    +x, the cart's centre is at column W/2 + x * scale."""
    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    scale = w / (4 * x_threshold)
    x, theta = float(state[0]), float(state[2])
    cart_w, cart_h, track_y = 50.0, 30.0, 0.75 * h
    cx = w / 2 + x * scale
    img[int(track_y), :] = TRACK_COLOR
    rows = np.arange(h)[:, None] + 0.5
    cols = np.arange(w)[None, :] + 0.5
    cart = (np.abs(cols - cx) <= cart_w / 2) & (np.abs(rows - track_y) <= cart_h / 2)
    img[cart] = CART_COLOR
    axle_y = track_y - cart_h / 4
    length, half_width = pole_length * scale, 5.0
    tip = np.array([cx + length * np.sin(theta), axle_y - length * np.cos(theta)])
    base = np.array([cx, axle_y])
    d = tip - base
    t = np.clip(((cols - base[0]) * d[0] + (rows - base[1]) * d[1]) / float(d @ d), 0.0, 1.0)
    dist2 = (cols - base[0] - t * d[0]) ** 2 + (rows - base[1] - t * d[1]) ** 2
    img[dist2 <= half_width**2] = POLE_COLOR
    img[(cols - cx) ** 2 + (rows - axle_y) ** 2 <= half_width**2] = AXLE_COLOR
    return img
