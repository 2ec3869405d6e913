"""What a log's rewards allow a discounted return to be, in NumPy (no JAX): the bounds that fitted Q
evaluation clips its estimates to and the value the table stage gives a rarely tried pair."""

from __future__ import annotations

import numpy as np


def value_range(reward: np.ndarray, terminal: np.ndarray, gamma: float) -> tuple[float, float]:
    """The discounted returns a log's rewards allow: rows that did not fail add up to 1 / (1 - gamma) times
    their range, a failing row (absorbing: once at most) adds its own reward; 0 is always inside."""
    r, term = np.asarray(reward, np.float64), np.asarray(terminal, bool)
    ok, fail = r[~term], r[term]
    lo = min(ok.min(initial=0.0), 0.0) / (1.0 - gamma) + min(fail.min(initial=0.0), 0.0)
    hi = max(ok.max(initial=0.0), 0.0) / (1.0 - gamma) + max(fail.max(initial=0.0), 0.0)
    return float(lo), float(hi)
