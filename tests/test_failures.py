"""A log whose failures are not named: the hint and the constant planning reward (issue 39)."""

from __future__ import annotations

import numpy as np
import pytest

from mpen.data.failures import check_reward_signal, constant_planning_reward, unnamed_failures
from mpen.data.transitions import Transitions


def log(rewards: list[list[float]], terminal: bool = False) -> Transitions:
    """One episode per list of rewards (3 observables of zeros, action 0); ``terminal``: each episode's
    last row is a failure."""
    reward = np.concatenate([np.asarray(r, float) for r in rewards])
    episode = np.concatenate([np.full(len(r), i) for i, r in enumerate(rewards)])
    term = np.zeros(len(reward), bool)
    if terminal:
        term[np.r_[np.flatnonzero(np.diff(episode)), len(reward) - 1]] = True
    return Transitions(np.zeros((len(reward), 3)), np.zeros(len(reward), np.int64), reward, term, episode)


def test_failure_rewards_on_last_rows_without_a_failure_column_are_named():
    t = log([[0, 0, -1], [0, 0, 0, -1], [0, 0]])  # two failures, one truncation
    hint = unnamed_failures(t)
    assert hint is not None and "(-1)" in hint and "2 of 3 episodes" in hint and "--terminal" in hint
    assert constant_planning_reward(t) == 0.0  # the planners' rows: every reward 0
    with pytest.raises(ValueError, match=r"is 0 and no row is a failure.*--terminal-on-last"):
        check_reward_signal(t)


def test_no_hint_when_the_failures_are_named_or_the_pattern_is_absent():
    assert unnamed_failures(log([[0, 0, -1], [0, -1]], terminal=True)) is None
    assert constant_planning_reward(log([[0, 0, -1], [0, -1]], terminal=True)) is None  # failures kept
    assert unnamed_failures(log([[0, -1, -1], [0, 0, 0]])) is None  # the lowest reward mid-episode too
    assert unnamed_failures(log([[1, 2, 3], [2, 2, 1]])) is None  # the lowest reward not at an end only
    assert unnamed_failures(log([[-1], [-1]])) is None  # every row is a last row: nothing to compare
    t = log([[0.5, 0.1, 0.3], [0.2, 0.4]])  # a plant reward: varies along the episodes
    assert unnamed_failures(t) is None and constant_planning_reward(t) is None
    check_reward_signal(t)
    failing = log([[-1, -1, -1], [-1, -1]], terminal=True)  # -1 per step, failures named: a signal
    assert constant_planning_reward(failing) is None
    check_reward_signal(failing)


def test_last_rows_marks_each_episodes_end():
    t = log([[0, 0, -1], [0], [0, 0]])
    np.testing.assert_array_equal(t.last_rows, [False, False, True, True, False, True])
