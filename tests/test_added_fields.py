"""Settings added after the first files are marked on their field (``mpen.dotted.added``), and every
compatibility rule is derived from the marks: the derived tables equal the ones that were kept by hand
before (copied here as they were), and a marked field at its default leaves no trace in a model's or a run's
recorded settings."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from mpen import dotted
from mpen.experiments.config import ExperimentConfig, override
from mpen.experiments.runner.rundir import LATER_DEFAULTS, trial_settings
from mpen.models.settings import MPEN_LATER_FIELDS, TRAIN_LATER_FIELDS, MPENConfig, TrainConfig

# the hand-kept tables as they stood before the marks replaced them
MPEN_TABLE = {
    "target": "reward",
    "linear_skip": False,
    "input_clip": 0.0,
    "observation_weight": 0.0,
    "observation_columns": (),
}
TRAIN_TABLE = {
    "lr_schedule": "constant",
    "final_lr": 0.01,
    "horizon_decay": 1.0,
    "weight_decay": 0.0,
    "input_noise": 0.0,
    "val_split": "shared",
    "weight_average": 0.0,
    "noise_window": 0,
}
RUN_TABLE = {
    "condition_sets": [],
    "protocol.vote": 1,
    "protocol.explore_cap": 0,
    "protocol.q_snapshots": 1,
    "protocol.prior": "none",
    "mpc": {
        "candidates": "nudge",
        "horizon": 0,
        "gamma": 1.0,
        "rest_action": 1,
        "rounds": 0,
        "round_transitions": 2500,
        "epsilon": 0.1,
    },
    "lqr": {
        "state_weights": [1.0, 1.0, 10.0, 1.0],
        "observation_weights": [1.0, 1.0, 10.0],
        "action_weight": 0.01,
        "deadband": 0.5,
        "ridge": 1e-6,
        "fit_horizon": 1,
    },
}


def test_the_derived_tables_are_the_hand_kept_ones():
    assert MPEN_LATER_FIELDS == MPEN_TABLE
    assert TRAIN_LATER_FIELDS == TRAIN_TABLE
    assert LATER_DEFAULTS == RUN_TABLE


def test_a_model_records_a_later_field_only_away_from_its_default():
    plain = MPENConfig(obs_dim=3, action_dim=3).to_dict()
    assert not set(MPEN_TABLE) & set(plain) and {"past", "future", "state_dim"} <= set(plain)
    assert MPENConfig(obs_dim=3, action_dim=3, linear_skip=True).to_dict()["linear_skip"] is True
    assert not set(TRAIN_TABLE) & set(TrainConfig().to_dict())
    assert TrainConfig(noise_window=5).to_dict()["noise_window"] == 5


def test_a_run_records_a_later_setting_only_away_from_its_default():
    base = trial_settings(ExperimentConfig())
    assert "vote" not in base["protocol"] and "mpc" not in base and "condition_sets" not in base
    voted = trial_settings(override(ExperimentConfig(), "protocol.vote", "3"))
    assert voted["protocol"]["vote"] == 3 and {k: v for k, v in voted.items() if k != "protocol"} == {
        k: v for k, v in base.items() if k != "protocol"
    }


@dataclass(frozen=True)
class Inner:
    old: int = 1
    new: float = dotted.added("run", default=0.5)


@dataclass(frozen=True)
class Outer:
    inner: Inner = Inner()
    section: Inner = dotted.added("run", default=Inner())
    weights: tuple[float, ...] = dotted.added("model", since=3, default=(1.0, 2.0))


def test_marks_are_found_through_nested_settings_and_by_kind():
    assert dotted.added_keys(Outer(), "run") == {"inner.new": 0.5, "section": {"old": 1, "new": 0.5}}
    assert dotted.added_keys(Outer(), "model") == {"weights": [1.0, 2.0]}  # as JSON has it
    assert dotted.added_fields(Outer, "model") == {"weights": (1.0, 2.0)}
    assert dotted.without_added_defaults(Outer(weights=(3.0,)), "model")["weights"] == (3.0,)
    assert "weights" not in dotted.without_added_defaults(Outer(), "model")
    with pytest.raises(ValueError, match="kind must be one of"):
        dotted.added("plant", default=1)
