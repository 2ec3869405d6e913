"""The documented limits on what mpen reads and trains (docs/input-validation.md lists them and why).

Model and policy directories are untrusted input: every size in them is bounded here and checked against the
weight shapes, so a tampered file is refused before anything large is allocated. Settings that would exhaust
memory are refused before training starts. No heavy imports: the deployable policy uses this module.
"""

from __future__ import annotations

import os

MAX_LAGS = 1_000  # past lags P and future lags F of an MPEN (the paper: P = 10, F = 26); also rcnn's horizon
MAX_FIT_HORIZON = 100  # lqr.fit_horizon: the refinement's Jacobian grows with it (rows x steps x parameters)
MAX_PARAMETERS = 10_000_000  # weights of one MPEN (the paper's: about 1,000)
MAX_TABLE_STATES = 2_000_000  # grid cells of a policy table (bins ** state_dim)
MAX_ACTIONS = 1_000  # discrete action labels
MAX_MEMBERS = (
    64  # restarts of one fit, and so the networks of an ensemble forecast (mpen fit --forecast mean)
)
MAX_JSON_BYTES = 64 * 2**20  # config.json / policy.json
MAX_JSON_DEPTH = 32  # nesting of those JSON documents (mpen writes at most 4)
MAX_WEIGHTS_BYTES = 512 * 2**20  # weights.safetensors of a model or policy
MAX_MAGNITUDE = (
    1e15  # |value| of an observation, reward or continuous action (float32 training, squared errors)
)
MAX_RIDGE_FEATURES = 4_096  # inputs of evaluate's ridge reference
DEFAULT_MEMORY_GB = 8.0  # estimated memory of any command; MPEN_MEMORY_LIMIT_GB overrides it


def memory_limit_bytes() -> int:
    """The memory limit of every command: ``MPEN_MEMORY_LIMIT_GB`` (GiB) from the environment, else 8 GiB."""
    value = os.environ.get("MPEN_MEMORY_LIMIT_GB", "")
    try:
        gb = float(value) if value.strip() else DEFAULT_MEMORY_GB
    except ValueError:
        raise ValueError(f"MPEN_MEMORY_LIMIT_GB must be a number of GiB, got {value!r}") from None
    if not gb > 0 or gb == float("inf"):
        raise ValueError(f"MPEN_MEMORY_LIMIT_GB must be a positive number of GiB, got {value!r}")
    return int(gb * 2**30)


MAX_SWEEP_POINTS = 10_000  # runs of one `mpen reproduce --grid/--sweep` (the grid's product)
MAX_TRIALS = 100_000  # trials per condition of `mpen reproduce`
MAX_LEARN_TRANSITIONS = 10_000_000  # plant transitions of one `mpen learn` (its log is held in memory)
MAX_INTEGER_OPTION = 2**31 - 1  # every integer option of the CLI (JAX counts in int32)
MAX_SEED = 2**31 - 1  # --seed (and seed + trial) must be a non-negative int32
MAX_SWEEP_BYTES = 1 * 2**20  # a sweep file (.toml / .json)
# bytes of memory per byte of a data file while it is parsed and checked (pandas' columns, the checks'
# float64 copies, the windows' sources): a file may be at most the memory limit / this factor
READ_FACTOR = {"csv": 4, "parquet": 16, "npz": 4}


def check_memory(need: int, what: str, hint: str) -> None:
    """ValueError when ``need`` bytes (an estimate of what ``what`` allocates) pass the memory limit; the
    message says how much, the limit and ``hint`` (which option to lower)."""
    limit = memory_limit_bytes()
    if need > limit:
        raise ValueError(
            f"{what} would need about {need / 2**30:,.3g} GiB, more than the limit of "
            f"{limit / 2**30:.3g} GiB (MPEN_MEMORY_LIMIT_GB); {hint}"
        )
