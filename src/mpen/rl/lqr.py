"""A linear model of the plant fitted by least squares, and the linear-quadratic regulator through it.

The model-based floor of the data-efficiency comparison: a plant whose dynamics are smooth near its
operating point needs very little data for a linear model ``x' = A x + B f`` (``f`` the action's force), and
the discrete-time LQR gain ``K`` of that model, ``f = -K x``, stabilizes it. Discrete actions follow the
sign of the LQR force: the strongest push that way, or the action without force where ``|f|`` is below a
dead band. NumPy and SciPy only; the online protocol refits the model on all transitions at every re-plan.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg


@dataclass(frozen=True)
class LQRConfig:
    """The regulator's costs and the model fit."""

    state_weights: tuple[float, ...] = (1.0, 1.0, 10.0, 1.0)  # Q = diag(weights), one per feature
    action_weight: float = 0.01  # R: the cost of force
    deadband: float = 0.5  # |LQR force| below this: the action without force
    ridge: float = 1e-6  # Tikhonov term of the least-squares fit (relative to the data's scale)

    def __post_init__(self) -> None:
        weights = tuple(float(w) for w in self.state_weights)
        object.__setattr__(self, "state_weights", weights)
        if not weights or min(weights) < 0 or not all(np.isfinite(weights)):
            raise ValueError(f"lqr.state_weights must be finite and >= 0, got {self.state_weights}")
        for name in ("action_weight", "ridge"):
            value = getattr(self, name)
            if not 0 < value < float("inf"):
                raise ValueError(f"lqr.{name} must be a positive number, got {value}")
        if not 0 <= self.deadband < float("inf"):
            raise ValueError(f"lqr.deadband must be a number >= 0, got {self.deadband}")


def fit_linear_model(
    x: np.ndarray, force: np.ndarray, x_next: np.ndarray, ridge: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """Least squares ``x_next = A x + B force`` over rows (N, D), (N,), (N, D); returns A (D, D) and B (D, 1).
    The ridge term is ``ridge`` times the mean squared regressor, so it does not depend on the units."""
    z = np.column_stack([np.asarray(x, np.float64), np.asarray(force, np.float64)])
    gram = z.T @ z
    gram += ridge * max(np.trace(gram) / gram.shape[0], 1e-12) * np.eye(gram.shape[0])
    coef = np.linalg.solve(gram, z.T @ np.asarray(x_next, np.float64))  # (D + 1, D)
    return coef[:-1].T, coef[-1:].T


def lqr_gain(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: float) -> np.ndarray | None:
    """The discrete-time LQR gain K (D,) of ``x' = A x + B f`` under ``sum x'Qx + r f^2``, or None where the
    Riccati equation has no stabilizing solution (the model is not stabilizable, or the fit is degenerate)."""
    try:
        p = linalg.solve_discrete_are(a, b, q, np.array([[r]]))
    except (ValueError, np.linalg.LinAlgError):
        return None
    k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)[0]
    if not np.all(np.isfinite(k)) or np.max(np.abs(np.linalg.eigvals(a - b @ k[None, :]))) >= 1.0:
        return None
    return k


def plan(records: dict, cfg: LQRConfig, forces: np.ndarray) -> np.ndarray | None:
    """The LQR gain from a trial's records ("x", "action", "x_next", "terminal", "first"): the model is fitted
    on the rows whose next state is known (not terminal) and whose own state is not an episode's first
    (a feature that needs the step before is not yet right there). None when there are too few such rows or
    no stabilizing gain."""
    keep = ~np.asarray(records["terminal"], bool)
    if "first" in records:
        keep &= ~np.asarray(records["first"], bool)
    x = np.asarray(records["x"], np.float64)[keep]
    if len(x) <= x.shape[1] + 1:
        return None
    force = np.asarray(forces, np.float64)[np.asarray(records["action"], int)[keep]]
    a, b = fit_linear_model(x, force, np.asarray(records["x_next"], np.float64)[keep], cfg.ridge)
    weights = np.asarray(cfg.state_weights)
    if len(weights) != x.shape[1]:
        raise ValueError(f"lqr.state_weights needs one weight per feature ({x.shape[1]}), got {len(weights)}")
    return lqr_gain(a, b, np.diag(weights), cfg.action_weight)


def action(gain: np.ndarray, x: np.ndarray, forces: np.ndarray, deadband: float) -> int:
    """The discrete action for LQR force ``-gain @ x`` (NumPy reference of the agent's JAX rule)."""
    u = -float(np.dot(gain, x))
    if abs(u) < deadband:
        return int(np.argmin(np.abs(forces)))
    return int(np.argmax(forces) if u > 0 else np.argmin(forces))
