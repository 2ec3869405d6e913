"""The model-predictive planner: no training at all; the policy carries the model's networks and a set of
candidate plans, and at every step applies the first action of the plan whose forecast rewards are best
(:class:`mpen.deploy.mpc.MPCController`).

Candidates (``MPCConfig.candidates``): "nudge" (each action once, then the rest action for the remaining
steps: one step of policy improvement on resting, re-planned at every step), "held" (each action for the
whole horizon), or "both". The rest action is ``rest_action`` (a label, or comma-separated numbers), by
default the action set's zero action for continuous actions, or the numeric label in the middle of the
labels' range (1 of 0, 1, 2: the action without force, as the lqr planner centres numeric labels)."""

from __future__ import annotations

import jax
import numpy as np

from mpen.data.io import Dataset
from mpen.deploy.files import label_names
from mpen.deploy.mpc import PARTS, MPCController, candidate_plans, check_candidates
from mpen.deploy.policy import Policy
from mpen.models.checkpoint import MPENModel
from mpen.models.planning import plan_action
from mpen.stages.common import (
    Steps,
    centred_label_values,
    check_through_model,
    model_policy,
    model_summary,
    n_actions,
    planning_actions,
)
from mpen.stages.settings import MPCPlanSettings as Settings

MEMORY_HINT = "use a smaller --horizon"


def memory(
    model: MPENModel, n_rows: int, settings: Settings, n_actions: int, observation: bool = False
) -> int:
    """Estimated bytes of the controller: its plans and a copy of the networks it carries (the networks'
    steps per decision are bounded by the policy's own limit)."""
    horizon = settings.horizon or model.config.future + 1
    plans = 2 * n_actions * horizon
    nets = model.n_forecast_members if settings.members and model.forecast_members is not None else 1
    return 8 * plans + 8 * 2 * nets * model.config.n_params


def _middle_label(keys: list[str]) -> int | None:
    """The index of the numeric label in the middle of the labels' range (the one of value 0 as the lqr
    planner centres them: 1 of 0, 1, 2 and of -1, 0, 1), or None without one."""
    values = centred_label_values(keys)
    if values is None or not np.all(np.isfinite(values)):
        return None
    hit = np.flatnonzero(values == 0)
    return int(hit[0]) if len(hit) == 1 else None


def rest_index(model: MPENModel, action_set: np.ndarray | None, rest: str | None) -> int:
    """The controller index of the rest action ``rest`` (a label, or comma-separated numbers of a
    continuous action in the set); by default the zero action of a continuous set, or the numeric label in
    the middle of the labels' range (1 of 0, 1, 2)."""
    if action_set is None:
        keys = label_names(model.action_labels)
        if rest is None:
            middle = _middle_label(keys)
            if middle is None:
                labels = ", ".join(repr(v) for v in model.action_labels)
                raise ValueError(
                    f"mpc candidates 'nudge' need the rest action among the labels {labels} (--rest-action)"
                )
            return middle
        if rest not in keys:
            raise ValueError(f"rest action {rest!r} is not one of the model's labels {', '.join(keys)}")
        return keys.index(rest)
    if rest is None:
        vec = np.zeros(action_set.shape[1])
    else:
        try:
            vec = np.asarray([float(v) for v in rest.split(",")], np.float64)
        except ValueError:
            raise ValueError(f"rest action {rest!r} must be comma-separated numbers") from None
    hit = np.flatnonzero(np.all(action_set == vec, axis=1)) if vec.shape == action_set.shape[1:] else []
    if len(hit) != 1:
        raise ValueError(f"rest action {vec.tolist()} is not in the action set (choose one of its rows)")
    return int(hit[0])


def plan(
    model: MPENModel,
    data: Dataset,
    settings: Settings,
    seed: int = 0,
    progress: Steps | None = None,
    action_set: np.ndarray | None = None,
) -> Policy:
    """An mpc policy: the model's networks (``members``: every forecast member) and the candidate plans.
    ``data`` only checks the action set against the logged range and names the columns; ``seed`` and
    ``progress`` are unused (nothing is trained)."""
    check_candidates(settings.candidates)  # before the rest action is looked for
    if model.config.target != "reward":
        raise ValueError("mpc needs a model that forecasts rewards (this one forecasts observations)")
    if not (0 < settings.gamma <= 1):
        raise ValueError(f"mpc gamma must be in (0, 1], got {settings.gamma}")
    check_through_model(model, "mpc", settings.horizon, settings.pessimism, settings.members)
    _, aset = planning_actions(model, data, action_set)  # checks the set against the logged range
    count = n_actions(model, aset)
    horizon = settings.horizon or model.config.future + 1
    rest = None if settings.candidates == "held" else rest_index(model, aset, settings.rest_action)
    plans = candidate_plans(settings.candidates, count, horizon, rest)
    if settings.members:
        members = {k: v for k, v in model.forecast_members.items() if k in PARTS}
    else:
        members = {
            k: jax.tree.map(lambda v: np.asarray(v)[None], v) for k, v in model.params.items() if k in PARTS
        }
    controller = MPCController(
        members=jax.tree.map(lambda v: np.asarray(v, np.float64), members),
        plans=plans,
        weights=settings.gamma ** np.arange(horizon, dtype=np.float64),
        action_inputs=np.eye(count) if aset is None else aset,
        pessimism=float(settings.pessimism),
        reward_scale=tuple(float(v) for v in model.reward_scale),
    )
    meta = {
        "method": "mpc",
        "mpc": settings.to_dict() | {"horizon": horizon, "plans": len(plans)},
        "model": model_summary(model),
    }
    return model_policy(model, data, meta, controller, aset)


def act(agent: dict, x: jax.Array) -> jax.Array:
    """The online agent's action for state x: the first action of the candidate plan (``agent["plans"]``,
    their inputs and forecast weights) whose rewards the MPEN (``agent["mpen"]``) forecasts best. Online, the
    rounds conditions rebuild its arrays (:class:`mpen.stages.online.RoundsStage`)."""
    return plan_action(agent["mpen"], x, agent["plans"], agent["plan_inputs"], agent["plan_weights"])
