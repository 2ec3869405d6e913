"""The table stage on continuous states: a grid (bins per dimension), a counted model on its cells and exact
policy iteration, with the settings that choose each (:class:`TableConfig`, the ``table.*`` settings of an
experiment and the options of `mpen plan`).

Transitions come as records: a dict of arrays ``x`` (N, D) continuous states, ``action`` (N,), ``reward``
(N,), ``x_next`` (N, D) the state after the step (ignored where ``terminal``) and ``terminal`` (N,) bool, the
same records :func:`mpen.rl.nfq.fit_q` fits. Nothing here knows the plant: task knowledge such as fixed
ranges for the grid is passed in.
"""

from __future__ import annotations

import numpy as np

from mpen.rl.discretize import Discretizer
from mpen.rl.policy_iteration import PIResult, policy_iteration
from mpen.rl.returns import value_range
from mpen.rl.settings import TableConfig
from mpen.rl.tabular import TabularModel, estimate_model


def fit_grid(
    x: np.ndarray,
    bins: int,
    table: TableConfig,
    fixed_ranges: tuple[np.ndarray, np.ndarray] | None = None,
) -> Discretizer:
    """The grid for states ``x`` (N, D) according to ``table.method``.

    "fixed": equal width over ``fixed_ranges`` (low, high), task knowledge that is not fitted; without
    them (a learned state has no known ranges) the robust uniform range of ``x``. "uniform": equal width over
    [quantile(clip), quantile(1 - clip)]; "sigma": mean +- sigma sd; "quantile": equal frequency; each after
    the optional rotation ``table.rotate``. ``table.components`` K > 0: the grid on the K leading principal
    axes of ``x`` (whitened with rotate "whiten", else PCA), K at most ``x``'s width; fixed ranges (task
    knowledge of the raw state) ignore the rotation and the components.
    """
    if table.method == "fixed" and fixed_ranges is not None:
        low, high = fixed_ranges
        return Discretizer.from_ranges(low, high, bins)
    method = "uniform" if table.method == "fixed" else table.method
    rotate, k = table.rotate, table.components
    if k:
        if k > x.shape[1]:
            raise ValueError(f"table.components ({k}) is more than the state's {x.shape[1]} dimensions")
        rotate = "pca" if rotate == "none" else rotate
    if method == "sigma":
        frame = Discretizer.fit(x, bins=bins, method="uniform", rotate=rotate, components=k)
        z = x if frame.center is None else (x - frame.center) @ frame.rotation
        mean, std = z.mean(0), np.maximum(z.std(0), 1e-6)
        edges = Discretizer.from_ranges(mean - table.sigma * std, mean + table.sigma * std, bins).edges
        return Discretizer(edges=edges, center=frame.center, rotation=frame.rotation)
    return Discretizer.fit(x, bins=bins, method=method, clip=table.clip, rotate=rotate, components=k)


def plan_table(
    records: dict, grid: Discretizer, table: TableConfig, n_actions: int, init_policy=None
) -> tuple[TabularModel, PIResult]:
    """The counted model of ``records`` on ``grid``'s cells, then policy iteration (discount
    ``table.gamma``; pairs tried fewer than ``table.min_count`` times are certain failure, every other pair
    gets ``table.failure_prior`` pseudo-counts of failure, see :func:`mpen.rl.tabular.estimate_model`; a
    failure is worth the lowest return the rewards allow, :func:`mpen.rl.returns.value_range`: the lowest
    reward, for -1 on failure and 0 else; also a cost forever where nothing fails, so that ending at a
    rarely tried pair never beats carrying on)."""
    reward = np.asarray(records["reward"])
    rare = value_range(reward, records["terminal"], table.gamma)[0] if len(reward) else None
    model = estimate_model(
        grid.transform(records["x"]),
        records["action"],
        records["reward"],
        grid.transform(records["x_next"]),
        records["terminal"],
        grid.n_states,
        n_actions,
        min_count=table.min_count,
        failure_prior=table.failure_prior,
        rare_reward=rare,
    )
    return model, policy_iteration(model, gamma=table.gamma, init_policy=init_policy)


def majority_policy(policies: list[np.ndarray], n_actions: int) -> np.ndarray:
    """Per cell the action most of ``policies`` (tables on the same grid, oldest first) choose; a tie goes
    to the newest policy's action among the tied ones."""
    stack = np.stack([np.asarray(p, np.int64) for p in policies])
    counts = (stack[..., None] == np.arange(n_actions)).sum(axis=0).astype(float)  # (S, A)
    counts[np.arange(stack.shape[1]), stack[-1]] += 0.5  # the newest breaks ties
    return counts.argmax(axis=1)


def same_grid(a: Discretizer | None, b: Discretizer | None) -> bool:
    """Whether two grids cut the states into the same cells (so their policy tables are comparable)."""
    if a is None or b is None:
        return a is b
    arrays = (grid_arrays(a), grid_arrays(b))
    return all(np.array_equal(arrays[0][k], arrays[1][k]) for k in ("edges", "center", "rotation"))


def grid_dims(table: TableConfig, state_dim: int) -> int:
    """Dimensions of a grid fitted on ``state_dim``-D states (``table.components`` or all of them)."""
    if table.components > state_dim:
        raise ValueError(f"table.components ({table.components}) exceeds the state's {state_dim} dimensions")
    return table.components or state_dim


def grid_arrays(grid: Discretizer) -> dict:
    """The grid as the arrays a policy or an agent looks states up with: edges (K, B-1), center (D,) and
    rotation (D, K)."""
    center = np.zeros(grid.in_dims) if grid.center is None else grid.center
    rotation = np.eye(grid.dims) if grid.rotation is None else grid.rotation
    return {"edges": grid.edges, "center": center, "rotation": rotation}
