"""A linear model of the plant fitted by least squares, and the linear-quadratic regulator through it.

The model-based floor of the data-efficiency comparison: a plant whose dynamics are smooth near its
operating point needs very little data for a linear model ``x' = A x + B f`` (``f`` the action's force), and
the discrete-time LQR gain ``K`` of that model, ``f = -K x``, stabilizes it. Discrete actions follow the
sign of the LQR force: the strongest push that way, or the action without force where ``|f|`` is below a
dead band. NumPy and SciPy only; the online protocol refits the model on all transitions at every re-plan.

On a learned state (the MPEN's, :func:`plan_latent`) the state has no set-point and no cost of its own: the
model is affine, the cost is on the plant's observables as a linear read-out of the state predicts them,
and the regulator acts around the model's equilibrium that puts those observables nearest to zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg, optimize

from mpen.deploy.limits import MAX_FIT_HORIZON


@dataclass(frozen=True)
class LQRConfig:
    """The regulator's costs and the model fit."""

    state_weights: tuple[float, ...] = (1.0, 1.0, 10.0, 1.0)  # Q = diag(weights), one per feature
    # on a learned state (plan_latent): the cost of the plant's first observables (the cart-pole's partial
    # view: x, x_dot, angle), read out of the state; later observables (distractors) cost nothing
    observation_weights: tuple[float, ...] = (1.0, 1.0, 10.0)
    action_weight: float = 0.01  # R: the cost of force
    deadband: float = 0.5  # |LQR force| below this: the action without force
    ridge: float = 1e-6  # Tikhonov term of the least-squares fit (relative to the data's scale)
    # > 1: the affine model of a learned state and its read-out are refined to predict the observables this
    # many steps ahead (from the one-step fits, least squares on open-loop rollouts: refine_output_error)
    fit_horizon: int = 1

    def __post_init__(self) -> None:
        for name in ("state_weights", "observation_weights"):
            weights = tuple(float(w) for w in getattr(self, name))
            object.__setattr__(self, name, weights)
            if not weights or min(weights) < 0 or not all(np.isfinite(weights)) or max(weights) == 0:
                raise ValueError(f"lqr.{name} must be finite, >= 0 and not all 0, got {weights}")
        for name in ("action_weight", "ridge"):
            value = getattr(self, name)
            if not 0 < value < float("inf"):
                raise ValueError(f"lqr.{name} must be a positive number, got {value}")
        if not 1 <= self.fit_horizon <= MAX_FIT_HORIZON:
            raise ValueError(f"lqr.fit_horizon must be in [1, {MAX_FIT_HORIZON}], got {self.fit_horizon}")
        if not 0 <= self.deadband < float("inf"):
            raise ValueError(f"lqr.deadband must be a number >= 0, got {self.deadband}")


def ridge_solve(z: np.ndarray, y: np.ndarray, ridge: float) -> np.ndarray:
    """Least squares ``y = z coef`` with a ridge term of ``ridge`` times the mean squared regressor (so it
    does not depend on the units); returns coef (P, K) for rows z (N, P), y (N, K)."""
    gram = z.T @ z
    gram += ridge * max(np.trace(gram) / gram.shape[0], 1e-12) * np.eye(gram.shape[0])
    return np.linalg.solve(gram, z.T @ y)


def fit_linear_model(
    x: np.ndarray, force: np.ndarray, x_next: np.ndarray, ridge: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """Least squares ``x_next = A x + B force`` over rows (N, D), (N,), (N, D); returns A (D, D) and B (D, 1)
    (:func:`ridge_solve`)."""
    z = np.column_stack([np.asarray(x, np.float64), np.asarray(force, np.float64)])
    coef = ridge_solve(z, np.asarray(x_next, np.float64), ridge)  # (D + 1, D)
    return coef[:-1].T, coef[-1:].T


def fit_affine_model(
    x: np.ndarray, force: np.ndarray, x_next: np.ndarray, ridge: float = 1e-6
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least squares ``x_next = A x + B force + c``; returns A (D, D), B (D, 1) and c (D,). Fitted on the
    centred rows, so the ridge term acts alike wherever the state lies."""
    x, force, x_next = (np.asarray(v, np.float64) for v in (x, force, x_next))
    mx, mf, mn = x.mean(axis=0), force.mean(), x_next.mean(axis=0)
    a, b = fit_linear_model(x - mx, force - mf, x_next - mn, ridge)
    return a, b, mn - a @ mx - b[:, 0] * mf


def rollout_starts(valid: np.ndarray, horizon: int, most: int) -> np.ndarray:
    """The rows t whose transitions t..t+horizon-1 are all ``valid`` (row t's next row is its successor),
    at most ``most`` of them, evenly spread."""
    n = len(valid)
    if n <= horizon:
        return np.zeros(0, int)
    ok = np.ones(n - horizon, bool)
    for j in range(horizon):
        ok &= valid[j : n - horizon + j]
    starts = np.flatnonzero(ok)
    if len(starts) > most:
        starts = starts[np.linspace(0, len(starts) - 1, most).round().astype(int)]
    return starts


def refine_output_error(
    x: np.ndarray,
    force: np.ndarray,
    y: np.ndarray,
    valid: np.ndarray,
    model: tuple,
    readout: tuple,
    horizon: int,
    most: int = 2_000,
) -> tuple[tuple, tuple]:
    """The affine model ``model`` = (A, B, c) and the read-out ``readout`` = (C, d) refined together by
    least squares on the observables: from each start row t (:func:`rollout_starts`) the model is rolled
    out open loop under the logged forces for ``horizon`` steps from the learned state ``x[t]``, and the
    read-out of every predicted state is compared with the observables ``y`` (N, K) that followed, each
    observable in units of its standard deviation. The targets are measurements, not the learned state
    itself, whose own estimation error would otherwise bias a one-step fit. Returns the start values where
    there is no such stretch."""
    a, b, c = model
    out, out_bias = readout
    d, k = x.shape[1], y.shape[1]
    starts = rollout_starts(valid, horizon, most)
    if len(starts) <= d + 2:
        return model, readout
    scale = np.maximum(y.std(axis=0), 1e-12)
    sizes = np.cumsum([d * d, d, d, k * d])

    def unpack(theta: np.ndarray):
        a_, b_, c_, out_, bias_ = np.split(theta, sizes)
        return a_.reshape(d, d), b_, c_, out_.reshape(k, d), bias_

    def residuals(theta: np.ndarray) -> np.ndarray:
        a_, b_, c_, out_, bias_ = unpack(theta)
        s, res = x[starts], []
        for j in range(horizon + 1):
            if j:
                s = s @ a_.T + np.outer(force[starts + j - 1], b_) + c_
            res.append(((s @ out_.T + bias_ - y[starts + j]) / scale).ravel())
        return np.concatenate(res)

    start = np.r_[a.ravel(), b.ravel(), c, out.ravel(), out_bias]
    a_, b_, c_, out_, bias_ = unpack(optimize.least_squares(residuals, start, method="trf", max_nfev=300).x)
    return (a_, b_[:, None], c_), (out_, bias_)


def fit_readout(x: np.ndarray, y: np.ndarray, ridge: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Least squares ``y = C x + d`` over rows (N, D), (N, K) (centred, as :func:`fit_affine_model`);
    returns C (K, D) and d (K,)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    mx, my = x.mean(axis=0), y.mean(axis=0)
    out = ridge_solve(x - mx, y - my, ridge).T  # (K, D)
    return out, my - out @ mx


def equilibrium(
    a: np.ndarray,
    b: np.ndarray,
    c: np.ndarray,
    out: np.ndarray,
    out_bias: np.ndarray,
    w: np.ndarray,
    r: float,
) -> tuple[np.ndarray, float]:
    """The steady state (x*, f*) of ``x = A x + B f + c`` whose read-out ``out x + out_bias`` costs least
    under ``diag(w)`` (plus ``r f^2``): the constrained least squares by its KKT system."""
    d = len(c)
    h = np.zeros((d + 1, d + 1))
    h[:d, :d] = out.T @ (w[:, None] * out)
    h[d, d] = r
    h += 1e-9 * max(np.trace(h) / (d + 1), 1e-12) * np.eye(d + 1)
    g = np.r_[out.T @ (w * out_bias), 0.0]
    m = np.column_stack([np.eye(d) - a, -b])  # (D, D + 1): the steady-state equation m z = c
    kkt = np.block([[h, m.T], [m, np.zeros((d, d))]])
    z = np.linalg.lstsq(kkt, np.r_[-g, c], rcond=None)[0]
    return z[:d], float(z[d])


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


@dataclass(frozen=True)
class LatentFit:
    """What :func:`fit_latent` fitted: the affine model ``x' = A x + B f + c``, the read-out
    ``y = C x + d`` of the weighted observables, the LQR gain K (None: no stabilizing one) and, with a gain,
    the equilibrium (x*, f*) and the force bias f* + K x*."""

    a: np.ndarray  # (D, D)
    b: np.ndarray  # (D, 1)
    c: np.ndarray  # (D,)
    out: np.ndarray  # (K, D)
    out_bias: np.ndarray  # (K,)
    gain: np.ndarray | None  # (D,)
    bias: float = 0.0
    x_star: np.ndarray | None = None
    f_star: float = 0.0

    @property
    def open_loop_radius(self) -> float:
        """The largest eigenvalue magnitude of A (at least 1: the model drifts without control)."""
        return float(np.max(np.abs(np.linalg.eigvals(self.a))))

    @property
    def closed_loop_radius(self) -> float | None:
        """The largest eigenvalue magnitude of A - B K (below 1 for a stabilizing gain; None without one)."""
        if self.gain is None:
            return None
        return float(np.max(np.abs(np.linalg.eigvals(self.a - self.b @ self.gain[None, :]))))


def fit_latent(records: dict, cfg: LQRConfig, forces: np.ndarray) -> LatentFit | None:
    """The fits behind :func:`plan_latent` (same records and settings), with the model and read-out kept;
    None where there are too few rows to fit."""
    keep = ~np.asarray(records["terminal"], bool)
    if "first" in records:
        keep &= ~np.asarray(records["first"], bool)
    x_all = np.asarray(records["x"], np.float64)
    x = x_all[keep]
    if len(x) <= 2 * (x.shape[1] + 2):
        return None
    force_all = np.asarray(forces, np.float64)[np.asarray(records["action"], int)]
    a, b, c = fit_affine_model(x, force_all[keep], np.asarray(records["x_next"], np.float64)[keep], cfg.ridge)
    obs = np.asarray(records["obs"], np.float64)
    w = np.asarray(cfg.observation_weights)
    if len(w) > obs.shape[1]:
        raise ValueError(f"lqr.observation_weights has {len(w)} weights for {obs.shape[1]} observables")
    y = obs[:, : len(w)]
    out, out_bias = fit_readout(x_all, y, cfg.ridge)
    if cfg.fit_horizon > 1:  # row t -> t + 1 is a transition where t did not fail and t + 1 starts nothing
        valid = np.zeros(len(x_all), bool)
        valid[:-1] = ~np.asarray(records["terminal"], bool)[:-1]
        if "first" in records:
            valid[:-1] &= ~np.asarray(records["first"], bool)[1:]
        (a, b, c), (out, out_bias) = refine_output_error(
            x_all, force_all, y, valid, (a, b, c), (out, out_bias), cfg.fit_horizon
        )
    q = out.T @ (w[:, None] * out)
    q += 1e-6 * max(np.trace(q) / len(q), 1e-12) * np.eye(len(q))  # every state direction costs a little
    gain = lqr_gain(a, b, q, cfg.action_weight)
    if gain is None:
        return LatentFit(a, b, c, out, out_bias, None)
    x_star, f_star = equilibrium(a, b, c, out, out_bias, w, cfg.action_weight)
    return LatentFit(a, b, c, out, out_bias, gain, f_star + float(gain @ x_star), x_star, f_star)


def plan_latent(records: dict, cfg: LQRConfig, forces: np.ndarray) -> tuple[np.ndarray, float] | None:
    """The regulator on a learned state (records "x": the state; "obs": the plant's observables): an affine
    model of the state, a read-out of the weighted observables (``cfg.observation_weights``) from it, the LQR
    gain K under the read-out's cost ``C' W C``, and the equilibrium (x*, f*) of :func:`equilibrium`.
    Returns (K, bias) for the force ``f = -K x + bias`` (bias = f* + K x*), or None as :func:`plan`
    (:func:`fit_latent` keeps the fits)."""
    fit = fit_latent(records, cfg, forces)
    if fit is None or fit.gain is None:
        return None
    return fit.gain, fit.bias


def action(gain: np.ndarray, x: np.ndarray, forces: np.ndarray, deadband: float, bias: float = 0.0) -> int:
    """The discrete action for LQR force ``-gain @ x + bias`` (NumPy reference of the agent's JAX rule)."""
    u = -float(np.dot(gain, x)) + bias
    if abs(u) < deadband:
        return int(np.argmin(np.abs(forces)))
    return int(np.argmax(forces) if u > 0 else np.argmin(forces))
