"""The simulated cart-pole logs (mpen.data.simulate): the controller's episodes and their targets."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from mpen.data.simulate import simulate_cartpole
from mpen.envs.cartpole import DEFAULT_PARAMS


def test_steered_controller_episodes_reach_the_track_ends_and_default_logs_are_unchanged():
    plain = simulate_cartpole(2, 20, 0.3, 300, seed=1, view="full")
    pd.testing.assert_frame_equal(
        plain, simulate_cartpole(2, 20, 0.3, 300, seed=1, view="full", target_spread=0)
    )
    steered = simulate_cartpole(2, 20, 0.3, 300, seed=1, view="full", target_spread=3.0)
    ctrl = steered[steered.behaviour == "controller"]
    # balanced poles far from the centre, and failures at the track's end
    assert (plain.x.abs() > 1.5).mean() == 0.0
    assert (ctrl.x.abs() > 1.5).mean() > 0.05
    edge = 0.95 * DEFAULT_PARAMS.x_threshold
    assert (ctrl[ctrl.terminal].x.abs() > edge).sum() >= 3
    assert (plain[plain.terminal].x.abs() > edge).sum() == 0
    # the random episodes come first and do not depend on the targets
    pd.testing.assert_frame_equal(
        plain[plain.behaviour == "random"], steered[steered.behaviour == "random"], check_like=True
    )
    with pytest.raises(ValueError, match="target_spread"):
        simulate_cartpole(1, 1, target_spread=np.inf)
