"""The paper's claim with its uncertainty (paper_claim): the late values are the summary's, and
the bootstrap share converges to the exact share over all equally likely resamples of the seeds."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from paper_claim import claim, late_by_seed

from mpen.experiments.results import LATE_POINTS, summary_rows


def trial(seed: int, values: list[float]) -> dict:
    curve = [
        {"transitions": 1000 * (k + 1), "balanced_mean": v, "balanced_min": v, "solved_runs": 0.0}
        for k, v in enumerate(values)
    ]
    return {"seed": seed, "curve": curve, "solved_at": None}


def doc(conditions: dict[str, dict[int, list[float]]]) -> dict:
    return {"conditions": {c: {"trials": [trial(s, v) for s, v in t.items()]} for c, t in conditions.items()}}


def test_late_values_are_the_summarys_and_the_share_is_the_exact_bootstrap():
    rng = np.random.default_rng(0)
    n = LATE_POINTS + 3
    d = doc(
        {
            "a": {s: list(rng.uniform(0, 1000, n)) for s in (0, 1, 2, 3)},
            "b": {s: list(rng.uniform(0, 1000, n)) for s in (1, 2, 3, 4)},  # seed 0 and 4 unpaired: left out
        }
    )
    late = late_by_seed(d, "a")
    by_hand = {
        t["seed"]: np.mean([p["balanced_mean"] for p in t["curve"][-LATE_POINTS:]])
        for t in d["conditions"]["a"]["trials"]
    }
    assert late == pytest.approx(by_hand)
    rows = {r["condition"]: r for r in summary_rows(d, cap=10**6)}
    assert np.median(list(late.values())) == pytest.approx(rows["a"]["late_balanced_median"])
    c = claim(d, "a", "b", factor=0.8, resamples=40_000)
    va = np.array([late[s] for s in (1, 2, 3)])
    vb = np.array([late_by_seed(d, "b")[s] for s in (1, 2, 3)])
    exact = np.mean(
        [
            np.median(va[list(i)]) >= 0.8 * np.median(vb[list(i)])
            for i in itertools.product(range(3), repeat=3)
        ]
    )
    assert c.trials == 3 and c.median_a == pytest.approx(np.median(va))
    assert c.holds == bool(np.median(va) >= 0.8 * np.median(vb))
    assert abs(c.share - exact) < 0.01 and 0 < exact < 1
    assert c.interval_a[0] >= va.min() and c.interval_a[1] <= va.max()
    assert claim(d, "a", "b", factor=0.8, resamples=40_000) == c, "same seed, same result"
    with pytest.raises(ValueError, match="share no seed"):
        claim(doc({"a": {0: [1.0]}, "b": {1: [1.0]}}), "a", "b")
