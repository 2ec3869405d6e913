"""The linear-regulator planner: an affine model of the recalled state and the LQR through it
(:func:`mpen.rl.lqr.fit_latent`), the cost on observables of the log read out of the state.

From the log's rows and their recalled states: a model ``s' = A s + B f + c`` of the state under the
action's input value ``f`` (its "force"), a read-out ``y = C s + d`` of the regulated observation columns
(raw values less their set-points), both refined to predict those observables ``fit_horizon`` steps ahead
open loop, then the discrete-time LQR gain under ``y' W y + r f^2`` around the model's steady state nearest
the set-points. The policy acts by the sign of ``f = -K s + bias``: the action of the largest value where f
is positive, of the smallest where it is negative, and the action of value 0 where ``|f| < deadband``.

Action values: numeric labels are their own values centred on the middle of their range (labels 0, 1, 2
are -1, 0, 1), or ``action_values`` names each label's value (0: the action without force). The model is
affine, so the scale of the values does not matter: the fit runs in units of the smallest gap between two
values, and ``deadband`` and ``action_weight`` are in those units too (the same regulator for labels 0, 1, 2
and values -10, 0, 10). Discrete actions only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from mpen.data.io import Dataset
from mpen.data.regulation import Regulation, infer_regulation
from mpen.deploy.controllers import LinearController
from mpen.deploy.files import label_names
from mpen.deploy.policy import Policy
from mpen.models.checkpoint import MPENModel
from mpen.rl import lqr as lqr_
from mpen.stages.common import (
    Steps,
    centred_label_values,
    model_policy,
    model_summary,
    recalled_states,
)
from mpen.stages.online import Builder, Grids, Setup, joined_rows, planning_rows
from mpen.stages.settings import LQRPlanSettings as Settings
from mpen.stages.settings import Pairs

MEMORY_HINT = "use a smaller --fit-horizon or fewer --regulate columns"
AUTO = "auto"  # --regulate auto: the columns the actions move, read from the log (mpen.data.regulation)
REFINE_ROWS = 2_000  # start rows of the refinement (refine_output_error's default)
DEFAULT_DEADBAND = 0.05  # gaps between action values: 0.5 N at the cart-pole's 10 N steps


def pairs(value: Pairs, what: str) -> list[tuple[str, float]]:
    """``value`` ("NAME=NUMBER,..." or a mapping) as (name, finite number) pairs of distinct names;
    ValueError naming ``what`` (the option)."""
    if value is None:
        return []
    if isinstance(value, Mapping):
        items = [(str(k), v) for k, v in value.items()]
    else:
        items = []
        for part in str(value).split(","):
            name, eq, number = part.strip().rpartition("=")
            if not eq or not name.strip():
                raise ValueError(f"{what} takes NAME=NUMBER pairs separated by commas, got {part.strip()!r}")
            items.append((name.strip(), number.strip()))
    out = []
    for name, v in items:
        try:
            number = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{what}: {name}={v} is not a number") from None
        if isinstance(v, bool) or not math.isfinite(number):
            raise ValueError(f"{what}: {name}={v} must be a finite number")
        out.append((name, number))
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise ValueError(f"{what} names {sorted({n for n in names if names.count(n) > 1})[0]!r} twice")
    if not out:
        raise ValueError(f"{what} is empty")
    return out


def is_auto(value: Pairs) -> bool:
    """Whether ``--regulate`` asks for the regulation read from the log."""
    return isinstance(value, str) and value.strip().lower() == AUTO


def regulated(
    settings: Settings, columns: list[str], reg: Regulation | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The column indices, weights and set-points of the regulated observables (``columns``: the model's
    observation columns). With ``--regulate auto`` they are ``reg``'s, read from the log
    (:func:`inferred`; a ``--setpoint`` replaces the log's median); before the log is read (``reg``
    None) only the set-points' names are checked and no column is returned."""
    targets = dict(pairs(settings.setpoint, "--setpoint"))
    for name in targets:
        if name not in columns:
            raise ValueError(f"{name!r} is not an observation column of the model ({', '.join(columns)})")
    if is_auto(settings.regulate):
        if reg is None:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        loose = [n for n in targets if n not in reg.columns]
        if loose:
            raise ValueError(
                f"--setpoint {loose[0]}: --regulate auto leaves the column out ({reg.describe()}); name the "
                "regulated columns with --regulate COLUMN=WEIGHT,..."
            )
        idx = np.asarray([columns.index(n) for n in reg.columns], np.int64)
        points = [targets.get(n, s) for n, s in zip(reg.columns, reg.setpoints, strict=True)]
        return idx, np.asarray(reg.weights), np.asarray(points)
    weights = pairs(settings.regulate, "--regulate") or [(c, 1.0) for c in columns]
    for name, _ in weights:
        if name not in columns:
            raise ValueError(f"{name!r} is not an observation column of the model ({', '.join(columns)})")
    if any(w < 0 for _, w in weights) or not any(w > 0 for _, w in weights):
        raise ValueError("--regulate weights must be >= 0 and not all 0")
    loose = [n for n in targets if n not in dict(weights)]
    if loose:
        raise ValueError(f"--setpoint {loose[0]}: the column is not regulated (add it to --regulate)")
    idx = np.asarray([columns.index(n) for n, _ in weights], np.int64)
    return idx, np.asarray([w for _, w in weights]), np.asarray([targets.get(n, 0.0) for n, _ in weights])


def inferred(model: MPENModel, data: Dataset) -> Regulation:
    """The regulation the log suggests for ``--regulate auto`` (:func:`infer_regulation` on the model's
    observation columns of ``data``)."""
    return infer_regulation(data.transitions, list(data.columns.obs), len(model.action_labels))


def action_values(model: MPENModel, settings: Settings) -> np.ndarray:
    """Every action label's input value (A,), 0 for the action without force: ``settings.action_values``,
    or numeric labels centred on the middle of their range."""
    labels = label_names(model.action_labels)
    given = pairs(settings.action_values, "--action-values")
    if given:
        known = dict(given)
        unknown = [n for n in known if n not in labels]
        if unknown:
            raise ValueError(f"--action-values: {unknown[0]!r} is not an action label ({', '.join(labels)})")
        missing = [n for n in labels if n not in known]
        if missing:
            raise ValueError(f"--action-values needs a value for every action label; {missing[0]!r} has none")
        values = np.asarray([known[n] for n in labels])
    else:
        values = centred_label_values(labels)
        if values is None:
            raise ValueError(
                f"the action labels ({', '.join(labels)}) are not numbers: give each its input value with "
                "--action-values, e.g. " + ",".join(f"{n}=..." for n in labels[:3])
            )
        if not np.all(np.isfinite(values)):
            raise ValueError(f"the action labels ({', '.join(labels)}) must be finite numbers")
    if len(np.unique(values)) != len(values):
        raise ValueError(f"the action values must be distinct, got {values.tolist()}")
    return values


def check(
    model: MPENModel, settings: Settings, columns: list[str], reg: Regulation | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """The settings against the model (``columns``: its observation columns), before any data is read or
    with ``--regulate auto``'s regulation of the log (``reg``): the regulated columns' indices, weights and
    set-points (:func:`regulated`), the action values (:func:`action_values`) and the dead band in gaps.
    ValueError for a model of continuous actions or a setting that does not fit it."""
    if not model.discrete:
        raise ValueError("--method lqr plans discrete actions only; this model's actions are continuous")
    idx, weights, targets = regulated(settings, columns, reg)
    values = action_values(model, settings)
    has_rest = bool(np.any(values == 0))
    deadband = settings.deadband if settings.deadband is not None else DEFAULT_DEADBAND if has_rest else 0.0
    if deadband > 0 and not has_rest:
        raise ValueError(
            "--deadband needs an action of value 0 (the action without force); with none, use --deadband 0"
        )
    return idx, weights, targets, values, float(deadband)


def memory(
    model: MPENModel, n_rows: int, settings: Settings, n_actions: int, observation: bool = False
) -> int:
    """Estimated peak bytes: the recalled states and records, and the refinement's residual Jacobian and its
    finite-difference copy (start rows x steps x observables by the model's and read-out's parameters)."""
    d = model.config.state_dim
    k = 0 if is_auto(settings.regulate) else len(pairs(settings.regulate, "--regulate"))
    k = k or model.config.obs_dim
    records = 8 * n_rows * (4 * d + 2 * k + 8)
    if settings.fit_horizon <= 1:
        return records
    residuals = min(n_rows, REFINE_ROWS) * (settings.fit_horizon + 1) * k
    params = d * d + 2 * d + k * d + k
    return records + 8 * 3 * residuals * params


def log_records(data: Dataset, states: np.ndarray, obs: np.ndarray) -> dict[str, np.ndarray]:
    """The rows of :func:`mpen.rl.lqr.fit_latent` from every row of the log: the recalled state, the next
    row's, the action index, the observables; "terminal" where no transition follows the row (a failure, or
    the last row of a truncated episode) and "first" at every episode start."""
    t = data.transitions
    n = t.n
    first = np.zeros(n, bool)
    first[t.episode_starts] = True
    last = t.last_rows
    return {
        "x": states,
        "x_next": np.r_[states[1:], states[-1:]],
        "action": np.asarray(t.action, np.int64),
        "terminal": np.asarray(t.terminal, bool) | last,
        "first": first,
        "obs": obs,
    }


def plan(
    model: MPENModel,
    data: Dataset,
    settings: Settings,
    seed: int = 0,
    progress: Steps | None = None,
    action_set: np.ndarray | None = None,
) -> Policy:
    """A linear-regulator policy on the recalled state (see the module). ValueError where the model's
    actions are continuous, a setting does not fit the model, or no stabilizing gain is found. ``seed`` and
    ``progress`` are unused (the fits are deterministic)."""
    if action_set is not None:
        raise ValueError("--method lqr plans discrete actions only (no action set)")
    columns = list(data.columns.obs)
    reg = inferred(model, data) if is_auto(settings.regulate) and model.discrete else None
    idx, weights, targets, values, deadband = check(model, settings, columns, reg)
    gap = float(np.min(np.diff(np.sort(values))))
    cfg = lqr_.LQRConfig(
        observation_weights=tuple(weights),
        action_weight=settings.action_weight,
        deadband=deadband,
        ridge=settings.ridge,
        fit_horizon=settings.fit_horizon,
    )
    states = recalled_states(model, data)
    obs = np.asarray(data.transitions.obs, np.float64)[:, idx] - targets
    records = log_records(data, states, obs)
    fit = lqr_.fit_latent(records, cfg, values / gap)
    if fit is None:
        need = 2 * (states.shape[1] + 2) + 1
        raise ValueError(f"too few transitions for --method lqr ({need} rows with a successor needed)")
    if fit.gain is None:
        raise ValueError(
            "no stabilizing regulator: the affine model of the recalled state (open-loop spectral radius "
            f"{fit.open_loop_radius:.4g}) admits no stabilizing LQR gain; try another --fit-horizon, "
            "--regulate or --action-weight, or more data"
        )
    controller = LinearController(
        gain=gap * fit.gain, bias=gap * fit.bias, forces=values, deadband=gap * deadband
    )
    labels = label_names(model.action_labels)
    meta = {
        "method": "lqr",
        "lqr": settings.to_dict()
        | {
            "regulate": {columns[i]: float(w) for i, w in zip(idx, weights, strict=True)},
            "setpoint": {columns[i]: float(v) for i, v in zip(idx, targets, strict=True)},
            "action_values": dict(zip(labels, values.tolist(), strict=True)),
            "deadband": deadband,
            "value_gap": gap,
        }
        | ({} if reg is None else {"inferred": {"why": reg.describe(), "response": reg.response}}),
        "rows": len(states),
        "transitions": int(np.sum(~records["terminal"] & ~records["first"])),
        "stabilizing": True,
        "open_loop_radius": fit.open_loop_radius,
        "closed_loop_radius": fit.closed_loop_radius,
        "equilibrium_force": gap * fit.f_star,
        "model": model_summary(model),
    }
    return model_policy(model, data, meta, controller)


def act(agent: dict, x: jax.Array) -> jax.Array:
    """The online agent's action for features x: its linear controller's (:func:`linear_action`)."""
    return linear_action(agent["gain"], agent["forces"], agent["deadband"], x, agent.get("bias"))


def linear_action(
    gain: jax.Array, forces: jax.Array, deadband: jax.Array, x: jax.Array, bias: jax.Array | None = None
) -> jax.Array:
    """The action of a linear controller (:mod:`mpen.rl.lqr`): force u = -gain @ x (+ bias); the strongest
    push in u's direction, or the action without force where |u| < deadband."""
    u = -jnp.dot(gain, x)
    if bias is not None:
        u = u + bias
    push = jnp.where(u > 0, jnp.argmax(forces), jnp.argmin(forces))
    return jnp.where(jnp.abs(u) < deadband, jnp.argmin(jnp.abs(forces)), push)


def online(regulator: lqr_.LQRConfig, forces: np.ndarray, latent: bool = False) -> Builder:
    """The regulator stage of ``run_online`` with these settings: ``forces`` (A,) each action's force;
    ``latent``: the features are a learned state (:func:`mpen.rl.lqr.plan_latent`)."""
    return lambda setup: Online(setup, regulator, forces, latent)


class Online(Grids):
    """Online, per trial the regulator's latest stabilizing gain, refitted on all of the trial's planning rows
    at every re-plan; a trial keeps its last gain while no fit gives a stabilizing one (none at first: the
    action without force). ``latent``: the features are a learned state without a set-point of their own
    (:func:`mpen.rl.lqr.plan_latent`: the cost on the observables, a force bias)."""

    controller = "linear"

    def __init__(self, setup: Setup, regulator: lqr_.LQRConfig, forces: np.ndarray, latent: bool = False):
        super().__init__(**setup.grid())
        self.regulator, self.forces, self.latent = regulator, np.asarray(forces, np.float64), latent
        self.gains = [np.zeros(setup.dims) for _ in range(setup.trials)]
        self.biases = [0.0] * setup.trials

    def arrays(self, i: int) -> dict:
        control = {
            "forces": self.forces.astype(np.float32),
            "deadband": np.float32(self.regulator.deadband),
            "gain": self.gains[i].astype(np.float32),
        }
        if self.latent:
            control["bias"] = np.float32(self.biases[i])
        return super().arrays(i) | control

    def replan(self, done: int, point: int, data: list[dict]) -> None:
        for i, d in enumerate(data):
            rows = planning_rows(joined_rows(d))
            if self.latent:
                fit = lqr_.plan_latent(rows, self.regulator, self.forces)
                if fit is not None:
                    self.gains[i], self.biases[i] = fit
            else:
                gain = lqr_.plan(rows, self.regulator, self.forces)
                if gain is not None:
                    self.gains[i] = gain
