"""The cart-pole logs of the offline comparison (issue 39), written with mpen's simulator.

Each kind is what a plant engineer could hand over: ``random`` (a test campaign of uniformly random
actions), ``pd`` (the plant's mediocre controller, ``mpen simulate --controller pd --epsilon 0.2``) and
``pd-d16`` (the same with 16 irrelevant observables in the file). A log holds exactly ``transitions`` rows
(the episodes in order; the last one is cut off where the count is reached, which is not a failure).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from mpen.data.simulate import distractor_columns, simulate_cartpole, write_dataset
from mpen.envs import distractors as dist

TRANSITIONS = 25_000
MAX_STEPS = 1_000  # a controller's episode is truncated after this many rows (mpen simulate --max-steps)


@dataclass(frozen=True)
class LogKind:
    controller: str | None  # None: uniformly random actions; else the behaviour episodes' controller
    epsilon: float = 0.0  # its random-action probability
    distractors: int = 0  # irrelevant observables appended to the file


KINDS = {
    "random": LogKind(None),
    "pd": LogKind("pd", 0.2),
    "pd-d16": LogKind("pd", 0.2, 16),
}
CARTPOLE_COLUMNS = ["x", "x_dot", "theta"]


def obs_columns(kind: str) -> list[str]:
    """The observation columns of a log of ``kind``: the cart-pole's view, then its distractors."""
    d = KINDS[kind].distractors
    return CARTPOLE_COLUMNS + (dist.column_names(dist.make_params(d)) if d else [])


def make_log(kind: str, seed: int, transitions: int = TRANSITIONS) -> pd.DataFrame:
    """The first ``transitions`` rows of a simulated log of ``kind`` (more episodes are asked for until they
    are enough; the same seed gives the same log)."""
    spec = KINDS[kind]
    episodes = max(1, transitions // (20 if spec.controller is None else 300))
    while True:
        extra = distractor_columns(spec.distractors, seed) if spec.distractors else None
        if spec.controller is None:
            df = simulate_cartpole(episodes, 0, max_steps=MAX_STEPS, seed=seed, extra=extra)
        else:
            df = simulate_cartpole(
                0, episodes, spec.epsilon, MAX_STEPS, seed, extra=extra, controller=spec.controller
            )
        if len(df) >= transitions:
            return df.iloc[:transitions].reset_index(drop=True)
        episodes *= 2


def write_log(kind: str, seed: int, path: Path, transitions: int = TRANSITIONS) -> Path:
    """Write the log (CSV) unless it is there already; returns its path."""
    path = Path(path)
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        write_dataset(path, make_log(kind, seed, transitions))
    return path
