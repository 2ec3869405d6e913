"""Policy iteration with exact sparse policy evaluation, and value iteration, on a :class:`TabularModel`."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from mpen.rl.tabular import TabularModel

__all__ = ["PIResult", "evaluate_policy", "policy_iteration", "q_values", "value_iteration"]

#: Improvement keeps the current action when its Q is within this of the best (avoids tie cycling).
TIE_TOL = 1e-12
#: Accepted true residual of the Krylov policy evaluation, relative to the value scale (see evaluate_policy).
RESIDUAL_TOL = 1e-13
KRYLOV_MAXITER = 300


@dataclass
class PIResult:
    """policy (S,) int64, values (S,) of that policy, q (S, A), iterations, and whether it converged."""

    policy: np.ndarray
    values: np.ndarray
    q: np.ndarray
    iterations: int
    converged: bool = True


def _check_gamma(gamma: float) -> float:
    gamma = float(gamma)
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")
    return gamma


def _check_policy(model: TabularModel, policy: Any) -> np.ndarray:
    policy = np.asarray(policy)
    if policy.shape != (model.n_states,):
        raise ValueError(f"policy must have shape ({model.n_states},), got {policy.shape}")
    if policy.size and not np.issubdtype(policy.dtype, np.integer):
        raise ValueError(f"policy must hold integers, got dtype {policy.dtype}")
    policy = policy.astype(np.int64)
    if policy.size and (policy.min() < 0 or policy.max() >= model.n_actions):
        raise ValueError(f"policy actions must lie in [0, {model.n_actions})")
    return policy


def q_values(model: TabularModel, values: Any, gamma: float) -> np.ndarray:
    """Q = reward + gamma * P @ V, shape (S, A); the absorbing terminal contributes value 0."""
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (model.n_states,):
        raise ValueError(f"values must have shape ({model.n_states},), got {values.shape}")
    future = (model.transitions @ values).reshape(model.n_states, model.n_actions)
    return model.reward + gamma * future


def evaluate_policy(
    model: TabularModel,
    policy: Any,
    gamma: float,
    solver: Literal["auto", "direct"] = "auto",
    x0: Any = None,
) -> np.ndarray:
    """Exact V of a deterministic ``policy``: the solution of (I - gamma P_pi) V = r_pi.

    Only states whose policy action has successors enter the sparse solve; every other state has
    V(s) = r_pi(s) in closed form, and those values enter the reduced system's right-hand side.
    solver "direct": sparse LU (SuperLU, minimum-degree on A + A^T, no pivoting: the system is
    strictly diagonally dominant). "auto" (default): BiCGSTAB started from ``x0`` (e.g. the previous
    policy's values, (S,)), accepted only if the true residual max|r_pi - (I - gamma P_pi) V| is at most
    ``RESIDUAL_TOL * max(1, max|r_pi| / (1 - gamma))``, so max|V - V_exact| <= that / (1 - gamma);
    otherwise it falls back to the direct LU. On grid-like models the LU fills in heavily and is
    several times slower than the Krylov solve.
    """
    gamma = _check_gamma(gamma)
    policy = _check_policy(model, policy)
    if solver not in ("auto", "direct"):
        raise ValueError(f"solver must be 'auto' or 'direct', got {solver!r}")
    n_states = model.n_states
    states = np.arange(n_states)
    r_pi = model.reward[states, policy].astype(np.float64)
    p_pi = model.transitions[states * model.n_actions + policy]
    live = np.diff(p_pi.indptr) > 0
    values = r_pi.copy()
    n_live = int(live.sum())
    if n_live == 0 or gamma == 0.0:
        return values
    p_live = p_pi[live]
    # Right-hand side: r_L + gamma * P_L,dead @ r_dead (dead states have closed-form values).
    rhs = r_pi[live] + gamma * (p_live @ np.where(live, 0.0, r_pi))
    col_map = np.full(n_states, -1, dtype=np.int64)
    col_map[live] = np.arange(n_live)
    cols = col_map[p_live.indices]
    rows = np.repeat(np.arange(n_live), np.diff(p_live.indptr))
    keep = cols >= 0
    diag = np.arange(n_live)
    system = sp.csr_matrix(
        (
            np.concatenate([np.ones(n_live), -gamma * p_live.data[keep]]),
            (np.concatenate([diag, rows[keep]]), np.concatenate([diag, cols[keep]])),
        ),
        shape=(n_live, n_live),
    )
    if solver == "auto":
        start = r_pi[live] if x0 is None else np.asarray(x0, dtype=np.float64)[live]
        tol = RESIDUAL_TOL * max(1.0, float(np.abs(rhs).max()) / (1.0 - gamma))
        solution, _ = spla.bicgstab(system, rhs, x0=start, rtol=0.0, atol=0.5 * tol, maxiter=KRYLOV_MAXITER)
        if np.all(np.isfinite(solution)) and np.abs(rhs - system @ solution).max() <= tol:
            values[live] = solution
            return values
    lu = spla.splu(
        system.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
    )
    values[live] = lu.solve(rhs)
    return values


def _improve(q: np.ndarray, policy: np.ndarray) -> np.ndarray:
    """Greedy policy; keeps the current action when within TIE_TOL of the best, else lowest best index."""
    states = np.arange(q.shape[0])
    best = q.argmax(axis=1)
    keep = q[states, policy] >= q[states, best] - TIE_TOL
    return np.where(keep, policy, best)


def policy_iteration(
    model: TabularModel,
    gamma: float = 0.9,
    init_policy: Any = None,
    max_iter: int = 200,
    solver: Literal["auto", "direct"] = "auto",
) -> PIResult:
    """Howard policy iteration with exact evaluation until the policy is stable.

    init_policy: warm start (S,); default is greedy on the immediate reward (ties -> lowest index).
    ``iterations`` counts policy evaluations (1 when the initial policy is already optimal).
    solver: see :func:`evaluate_policy`; each evaluation starts from the previous policy's values.
    Warns (RuntimeWarning) and returns the last evaluated policy if ``max_iter`` is reached.
    """
    gamma = _check_gamma(gamma)
    if max_iter < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")
    if init_policy is None:
        policy = model.reward.argmax(axis=1).astype(np.int64)
    else:
        policy = _check_policy(model, init_policy)
    values = None
    for it in range(1, max_iter + 1):
        values = evaluate_policy(model, policy, gamma, solver=solver, x0=values)
        q = q_values(model, values, gamma)
        new_policy = _improve(q, policy)
        if np.array_equal(new_policy, policy):
            return PIResult(policy=policy, values=values, q=q, iterations=it, converged=True)
        if it < max_iter:
            policy = new_policy
    msg = f"policy_iteration did not converge in {max_iter} iterations"
    warnings.warn(msg, RuntimeWarning, stacklevel=2)
    # A consistent (policy, values, q) triple: the last evaluated policy.
    return PIResult(policy=policy, values=values, q=q, iterations=max_iter, converged=False)


def value_iteration(
    model: TabularModel, gamma: float = 0.9, tol: float = 1e-12, max_iter: int = 100_000
) -> PIResult:
    """Reference solver: V <- max_a Q(V) from V = 0 until max|dV| <= tol * max(1, max|V|).

    Returns the greedy policy (ties -> lowest index) on the final Q; ``iterations`` counts sweeps.
    """
    gamma = _check_gamma(gamma)
    values = np.zeros(model.n_states)
    converged = False
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007
        new_values = q_values(model, values, gamma).max(axis=1)
        delta = np.max(np.abs(new_values - values), initial=0.0)
        values = new_values
        if delta <= tol * max(1.0, float(np.max(np.abs(values), initial=0.0))):
            converged = True
            break
    if not converged:
        msg = f"value_iteration did not converge in {max_iter} iterations"
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
    q = q_values(model, values, gamma)
    return PIResult(
        policy=q.argmax(axis=1).astype(np.int64), values=values, q=q, iterations=it, converged=converged
    )
