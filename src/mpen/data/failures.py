"""Whether a log's failures reach the planners: a log whose episodes end in an absorbing failure needs the
failure named (a terminal column, or terminal-on-last), else the failing transitions are truncations, the
last row of each episode has no next observation and is left out, and with it the only informative reward.

:func:`unnamed_failures` says when a log looks like that; :func:`constant_planning_reward` when the rows a
planner learns from have no reward signal left at all (:func:`check_reward_signal` refuses those).
"""

from __future__ import annotations

import numpy as np

from mpen.data.transitions import Transitions

FLAGS = "name the failure column (--terminal COLUMN) or use --terminal-on-last"


def unnamed_failures(t: Transitions) -> str | None:
    """Why the log looks as if its episodes end in failures that nothing names, or None: no row is terminal,
    and the lowest reward is found on episodes' last rows only, strictly below the reward of every other
    row (the pattern of a failure reward with the failure column left out)."""
    if t.n == 0 or t.terminal.any():
        return None
    last = t.last_rows
    if last.all():
        return None
    lowest = float(t.reward.min())
    ends = int(np.sum(last & (t.reward == lowest)))
    if ends == 0 or t.reward[~last].min() <= lowest:
        return None
    return (
        f"the lowest reward ({lowest:g}) is found only on the last rows of episodes ({ends:,} of "
        f"{int(last.sum()):,} episodes end with it) and no row is a failure: those transitions count as "
        "truncations, which the planners leave out; if the episodes end in failures, " + FLAGS
    )


def constant_planning_reward(t: Transitions) -> float | None:
    """The reward of every row a planner learns from (every row with a successor or a failure), when it is
    one value and no row is a failure (then every policy is as good as any other); None otherwise (with a
    failure a constant reward still ranks policies: by how long they last)."""
    if t.terminal.any():
        return None
    keep = ~t.last_rows
    r = t.reward[keep]
    if len(r) == 0 or not np.all(r == r[0]):
        return None
    return float(r[0])


def check_reward_signal(t: Transitions) -> None:
    """ValueError (one line, with the flag to use) when the rows a planner learns from carry one reward and
    no failure: a policy planned on them would be arbitrary."""
    value = constant_planning_reward(t)
    if value is None:
        return
    why = unnamed_failures(t)
    raise ValueError(
        f"every reward the planner would learn from is {value:g} and no row is a failure (the last row of an "
        "episode has no next observation and is left out), so any policy would do as well: "
        + (why if why is not None else "a reward that varies is needed, or " + FLAGS)
    )
