"""How sure a comparison of conditions is: the late balanced steps of every trial, their median with a
bootstrap interval over trials, and the paper's claim (condition A's late median at least ``factor`` times
condition B's) as a share of paired bootstrap resamples.

The trials of two conditions with the same seed are resampled together (the seed is the unit: it fixes
the networks' data, the starts and the exploration's random numbers of every condition alike).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpen.experiments.results import late


def late_by_seed(doc: dict, condition: str) -> dict[int, float]:
    """Per seed: the trial's late balanced steps (:func:`mpen.experiments.results.late`, whose median over
    trials is the summary's late median)."""
    return {int(t["seed"]): late(t) for t in doc["conditions"][condition]["trials"]}


@dataclass(frozen=True)
class Claim:
    """``a``'s late median >= ``factor`` x ``b``'s: the medians, their intervals, the bootstrap share."""

    a: str
    b: str
    factor: float
    median_a: float
    median_b: float
    interval_a: tuple[float, float]
    interval_b: tuple[float, float]
    holds: bool  # on the trials as run
    share: float  # of the paired bootstrap resamples in which it holds
    trials: int  # seeds both conditions ran

    def to_dict(self) -> dict:
        return self.__dict__ | {"interval_a": list(self.interval_a), "interval_b": list(self.interval_b)}


def claim(
    doc: dict,
    a: str,
    b: str,
    factor: float = 1.0,
    resamples: int = 10_000,
    level: float = 0.9,
    seed: int = 0,
) -> Claim:
    """The claim "late median of ``a`` >= ``factor`` x that of ``b``" on a results document (results.json
    of `mpen reproduce`), over the seeds both conditions ran; percentile intervals at ``level``."""
    la, lb = late_by_seed(doc, a), late_by_seed(doc, b)
    seeds = sorted(set(la) & set(lb))
    if not seeds:
        raise ValueError(f"conditions {a!r} and {b!r} share no seed")
    va = np.array([la[s] for s in seeds])
    vb = np.array([lb[s] for s in seeds])
    idx = np.random.default_rng(seed).integers(0, len(seeds), size=(resamples, len(seeds)))
    ma, mb = np.median(va[idx], axis=1), np.median(vb[idx], axis=1)
    q = [(1 - level) / 2, (1 + level) / 2]
    ia, ib = np.quantile(ma, q), np.quantile(mb, q)
    return Claim(
        a,
        b,
        factor,
        float(np.median(va)),
        float(np.median(vb)),
        (float(ia[0]), float(ia[1])),
        (float(ib[0]), float(ib[1])),
        bool(np.median(va) >= factor * np.median(vb)),
        float(np.mean(ma >= factor * mb)),
        len(seeds),
    )
