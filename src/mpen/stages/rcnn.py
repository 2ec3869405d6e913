"""The recurrent-control planner: a policy network trained through the frozen MPEN's future network
(:mod:`mpen.models.rcnn`; no plant interaction), started from the recalled states of the file. Continuous
actions are planned on a discrete set of them (default {-1, 0, 1}^A), as by the other planners."""

from __future__ import annotations

import jax
import numpy as np

from mpen.data.io import Dataset
from mpen.deploy.files import flatten_tree
from mpen.deploy.policy import Policy
from mpen.models.checkpoint import MPENModel
from mpen.models.rcnn import ControlConfig, greedy_action, train_policies
from mpen.stages.common import (
    Steps,
    check_through_model,
    model_summary,
    n_actions,
    network_policy,
    planning_actions,
    recalled_states,
)

Settings = ControlConfig
MEMORY_HINT = "use a smaller --horizon or fewer rows"


def memory(
    model: MPENModel, n_rows: int, control: ControlConfig, n_actions: int, observation: bool = False
) -> int:
    """Estimated peak bytes of training: the start states of every network, and one batch unrolled over the
    horizon through every network (forward and backward)."""
    cfg = model.config
    nets = model.n_forecast_members if control.members and model.forecast_members is not None else 1
    horizon = control.horizon or cfg.future + 1
    units = cfg.width + cfg.reward_hidden + control.hidden + n_actions + cfg.action_dim
    unrolled = 4 * 4 * nets * control.batch_size * horizon * units
    return unrolled + 8 * 2 * n_rows * nets * cfg.state_dim


def _lead(params: dict, members: list[dict]) -> int:
    """Which forecast member is the model's own network (the kept restart, whose state the policy reads)."""
    own = flatten_tree(params)
    for i, m in enumerate(members):
        theirs = flatten_tree(m)
        if theirs.keys() == own.keys() and all(np.array_equal(own[k], theirs[k]) for k in own):
            return i
    raise ValueError("none of the model's forecast members is its own network (the kept restart)")


def plan(
    model: MPENModel,
    data: Dataset,
    control: ControlConfig,
    seed: int = 0,
    progress: Steps | None = None,
    action_set: np.ndarray | None = None,
) -> Policy:
    """Recurrent control: a policy network on the MPEN's expanded state, trained to maximize the future
    network's predicted rewards from the recalled states of ``data``; ``progress(done, total)`` after each
    step. ``action_set`` (K, A): for a model trained on continuous actions, the actions to choose among
    (default {-1, 0, 1}^A)."""
    if control.steps < 1 or control.batch_size < 1:
        raise ValueError("steps and batch_size must be at least 1")
    check_through_model(model, "rcnn", control.horizon, control.pessimism, control.members)
    _, aset = planning_actions(model, data, action_set)  # checks the set against the logged range
    step = None if progress is None else (lambda k: progress(k, control.steps))
    count = n_actions(model, aset)
    future = model.config.future
    if control.members:
        members = model.forecast_members
        each = [jax.tree.map(lambda v, i=i: v[i], members) for i in range(model.n_forecast_members)]
        lead = _lead(model.params, each)
        states = np.stack([recalled_states(model, data, m) for m in each], axis=1).astype(np.float32)
        params = jax.tree.map(lambda v: np.asarray(v)[None], members)
        pi = train_policies(params, states[None], control, [seed], count, future, step, aset, lead)
    else:
        states = recalled_states(model, data).astype(np.float32)
        params = jax.tree.map(lambda v: np.asarray(v)[None], model.params)
        pi = train_policies(params, states[None], control, [seed], count, future, step, aset)
    pi = jax.tree.map(lambda v: np.asarray(v[0], np.float64), pi)
    s = model.config.state_dim
    head = {"mean": np.zeros(s), "std": np.ones(s), "layers": {"l0": pi["hid"], "l1": pi["out"]}}
    if "expand" in model.params:
        head["expand"] = model.params["expand"]
    meta = {
        "method": "rcnn",
        "rcnn": control.to_dict(),
        "start_states": len(states),
        "model": model_summary(model),
    }
    return network_policy(model, data, head, meta, aset)


def act(agent: dict, x: jax.Array) -> jax.Array:
    """The online agent's action for state x: its policy network's (``agent["pi"]``, through the MPEN's
    networks ``agent["mpen"]``). Online, the rounds conditions rebuild its arrays
    (:class:`mpen.stages.online.RoundsStage`)."""
    return greedy_action(agent["mpen"], agent["pi"], x)
