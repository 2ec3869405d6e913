"""Tests for mpen.rl.discretize: grid edges, flat indices, fitting, jax parity, serialization."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest

from mpen.rl import discretize as discretize_module
from mpen.rl.discretize import Discretizer, bin_index


def per_dim_bins(z: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Reference: number of edges strictly below each value, via searchsorted per dim."""
    return np.stack([np.searchsorted(edges[d], z[:, d], side="left") for d in range(edges.shape[0])], axis=1)


def test_from_ranges_hand_computed_edges_and_indices():
    disc = Discretizer.from_ranges([0.0, -1.0], [4.0, 1.0], bins=4)
    np.testing.assert_array_equal(disc.edges, [[1.0, 2.0, 3.0], [-0.5, 0.0, 0.5]])
    assert (disc.dims, disc.bins, disc.n_states) == (2, 4, 16)
    x = np.array(
        [
            [0.5, -0.9],  # (0, 0)
            [1.0, 0.0],  # values on an edge go to the lower bin: (0, 1)
            [1.0001, 0.0001],  # (1, 2)
            [3.5, 0.7],  # (3, 3)
            [-100.0, 100.0],  # beyond the outer edges: (0, 3)
            [100.0, -100.0],  # (3, 0)
            [np.inf, -np.inf],  # (3, 0)
        ]
    )
    expected = [0, 1, 6, 15, 3, 12, 12]
    got = disc.transform(x)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(bin_index(x, disc.edges), expected)
    assert disc.transform(x[3]).shape == ()
    assert int(disc.transform(x[3])) == 15


def test_flat_index_is_c_order_dim0_most_significant():
    rng = np.random.default_rng(0)
    edges = np.sort(rng.normal(size=(3, 4)), axis=1)
    x = rng.normal(scale=1.5, size=(500, 3))
    ref = np.ravel_multi_index(tuple(per_dim_bins(x, edges).T), (5, 5, 5))
    np.testing.assert_array_equal(bin_index(x, edges), ref)
    # dim 0 moves the index by B**(D-1): one step up in dim 0 only
    low = np.array([[edges[0, 0] - 1.0, edges[1, 0] - 1.0, edges[2, 0] - 1.0]])
    step0 = low.copy()
    step0[0, 0] = 0.5 * (edges[0, 0] + edges[0, 1])
    assert int(bin_index(step0, edges)[0] - bin_index(low, edges)[0]) == 25


def test_batch_shapes_are_preserved():
    disc = Discretizer.from_ranges(np.zeros(2), np.ones(2), bins=3)
    x = np.random.default_rng(1).random((4, 5, 2))
    out = disc.transform(x)
    assert out.shape == (4, 5)
    np.testing.assert_array_equal(out.reshape(-1), disc.transform(x.reshape(-1, 2)))


def test_center_and_rotation_are_applied_before_binning():
    edges = np.array([[0.0], [0.0]])
    center = np.array([1.0, 1.0])
    swap = np.array([[0.0, 1.0], [1.0, 0.0]])
    x = np.array([[2.0, 0.5]])  # centered: (1, -0.5); swapped: (-0.5, 1)
    assert int(bin_index(x, edges)[0]) == 3
    assert int(bin_index(x, edges, center=center)[0]) == 2
    assert int(bin_index(x, edges, center=center, rotation=swap)[0]) == 1


def test_uniform_fit_uses_robust_range():
    data = np.arange(1001.0)[:, None]
    np.testing.assert_allclose(Discretizer.fit(data, bins=4, clip=0.0).edges, [[250.0, 500.0, 750.0]])
    np.testing.assert_allclose(Discretizer.fit(data, bins=4, clip=0.1).edges, [[300.0, 500.0, 700.0]])
    # outliers beyond the clipped range fall into the outer bins
    disc = Discretizer.fit(data, bins=4, clip=0.1)
    np.testing.assert_array_equal(disc.transform([[-1e9], [1e9]]), [0, 3])


def test_quantile_fit_gives_equal_counts():
    rng = np.random.default_rng(2)
    data = np.column_stack([rng.normal(size=8000), rng.exponential(size=8000), rng.uniform(-3, 9, 8000)])
    disc = Discretizer.fit(data, bins=8, method="quantile")
    bins = per_dim_bins(data, disc.edges)
    for d in range(3):
        counts = np.bincount(bins[:, d], minlength=8)
        assert np.all(np.abs(counts - 1000) <= 2), counts
    # uniform edges on the same skewed dim are far from equal-frequency
    uniform = per_dim_bins(data, Discretizer.fit(data, bins=8).edges)
    assert np.bincount(uniform[:, 1], minlength=8).max() > 2000


def test_pca_rotation_decorrelates_and_whiten_normalizes():
    rng = np.random.default_rng(3)
    mix = np.array([[2.0, 0.0, 0.0], [1.5, 0.5, 0.0], [0.3, -0.2, 0.1]])
    data = rng.normal(size=(5000, 3)) @ mix.T + np.array([5.0, -2.0, 1.0])
    assert abs(np.corrcoef(data.T)[0, 1]) > 0.9
    pca = Discretizer.fit(data, rotate="pca")
    np.testing.assert_allclose(pca.center, data.mean(axis=0))
    np.testing.assert_allclose(pca.rotation.T @ pca.rotation, np.eye(3), atol=1e-12)
    cov = np.cov(((data - pca.center) @ pca.rotation).T)
    np.testing.assert_allclose(cov - np.diag(np.diag(cov)), 0.0, atol=1e-10)
    assert np.all(np.diff(np.diag(cov)) < 0)  # descending variance
    white = Discretizer.fit(data, rotate="whiten")
    np.testing.assert_allclose(np.cov(((data - white.center) @ white.rotation).T), np.eye(3), atol=1e-10)
    # edges were fitted in the rotated frame: uniform edges span the robust range of z
    z = (data - white.center) @ white.rotation
    low, high = np.quantile(z, 0.01, axis=0), np.quantile(z, 0.99, axis=0)
    expected = low[:, None] + (high - low)[:, None] * np.arange(1, 8)[None, :] / 8
    np.testing.assert_allclose(white.edges, expected, atol=1e-12)


@pytest.mark.parametrize("method", ["uniform", "quantile"])
@pytest.mark.parametrize("rotate", ["none", "pca", "whiten"])
def test_degenerate_dims_give_valid_edges(method, rotate):
    rng = np.random.default_rng(4)
    data = np.column_stack([rng.normal(size=200), np.full(200, 3.0), rng.integers(0, 2, 200).astype(float)])
    disc = Discretizer.fit(data, bins=8, method=method, rotate=rotate)
    assert disc.edges.shape == (3, 7)
    assert np.all(np.isfinite(disc.edges)) and np.all(np.diff(disc.edges, axis=1) > 0)
    out = disc.transform(data)
    assert out.min() >= 0 and out.max() < disc.n_states
    single = Discretizer.fit(np.full((10, 1), -7.0), bins=5, method=method, rotate=rotate)
    assert np.all(np.diff(single.edges, axis=1) > 0)


def test_numpy_and_jax_jit_agree():
    jax = pytest.importorskip("jax")
    jnp = jax.numpy
    rng = np.random.default_rng(5)
    data = rng.normal(size=(2000, 4)) @ rng.normal(size=(4, 4))
    x = rng.normal(size=(300, 4)) @ rng.normal(size=(4, 4)) * 1.3
    for rotate in ("none", "pca", "whiten"):
        disc = Discretizer.fit(data, bins=8, rotate=rotate)
        expected = disc.transform(x)
        fn = jax.jit(lambda v, d=disc: bin_index(v, d.edges, d.center, d.rotation))
        got = fn(jnp.asarray(x))
        assert jnp.issubdtype(got.dtype, jnp.integer) and got.shape == (300,)
        np.testing.assert_array_equal(np.asarray(got), expected)
        # also with all arguments traced jax arrays
        args = [jnp.asarray(a) for a in (disc.edges, disc.center, disc.rotation) if a is not None]
        if rotate == "none":
            traced = jax.jit(lambda v, e: bin_index(v, e))(jnp.asarray(x), *args)
        else:
            traced = jax.jit(lambda v, e, c, r: bin_index(v, e, c, r))(jnp.asarray(x), *args)
        np.testing.assert_array_equal(np.asarray(traced), expected)
        # single state, unbatched
        np.testing.assert_array_equal(np.asarray(fn(jnp.asarray(x[7]))), expected[7])


def test_dict_round_trip_through_json():
    rng = np.random.default_rng(6)
    data = rng.normal(size=(400, 3))
    for disc in (Discretizer.fit(data, rotate="whiten", method="quantile"), Discretizer.fit(data)):
        back = Discretizer.from_dict(json.loads(json.dumps(disc.to_dict())))
        np.testing.assert_array_equal(back.edges, disc.edges)
        for name in ("center", "rotation"):
            a, b = getattr(disc, name), getattr(back, name)
            assert (a is None) == (b is None)
            if a is not None:
                np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(back.transform(data), disc.transform(data))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"data": [[0.0, np.nan], [1.0, 2.0]]}, "finite"),
        ({"data": [1.0, 2.0, 3.0]}, "2-D"),
        ({"data": np.zeros((0, 2))}, "at least one"),
        ({"data": np.zeros((5, 2)), "bins": 1}, "bins"),
        ({"data": np.zeros((5, 2)), "bins": 2.5}, "bins"),
        ({"data": np.zeros((5, 2)), "method": "kmeans"}, "method"),
        ({"data": np.zeros((5, 2)), "rotate": "ica"}, "rotate"),
        ({"data": np.zeros((5, 2)), "clip": 0.5}, "clip"),
    ],
)
def test_fit_rejects_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Discretizer.fit(**kwargs)


def test_constructors_and_transform_reject_bad_input():
    with pytest.raises(ValueError, match="ascending"):
        Discretizer(edges=np.array([[0.0, 0.0]]))
    with pytest.raises(ValueError, match="ascending"):
        Discretizer(edges=np.array([[1.0, 0.0]]))
    with pytest.raises(ValueError, match="2-D"):
        Discretizer(edges=np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="center"):
        Discretizer(edges=np.array([[0.0], [1.0]]), center=np.zeros(3))
    with pytest.raises(ValueError, match="rotation"):
        Discretizer(edges=np.array([[0.0], [1.0]]), rotation=np.eye(3))
    with pytest.raises(ValueError, match="greater"):
        Discretizer.from_ranges([0.0, 1.0], [1.0, 1.0], bins=4)
    with pytest.raises(ValueError, match="shape"):
        Discretizer.from_ranges([0.0, 1.0], [1.0, 2.0, 3.0], bins=4)
    with pytest.raises(ValueError, match="bins"):
        Discretizer.from_ranges([0.0], [1.0], bins=1)
    disc = Discretizer.from_ranges([0.0, 0.0], [1.0, 1.0], bins=4)
    with pytest.raises(ValueError, match="last dimension"):
        disc.transform(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        disc.transform([[0.1, np.nan]])
    with pytest.raises(ValueError, match="edges"):
        Discretizer.from_dict({"center": None})


def test_rl_layer_does_not_import_jax():
    # the table stage is NumPy/SciPy only; the fitted Q learners (nfq.py, and fqe.py, which evaluates a fixed
    # policy with the same networks) and the one-step models of model-based evaluation (model_ope.py) are the
    # JAX parts here; their deployed form (mpen.deploy.policy) is NumPy
    for path in Path(discretize_module.__file__).parent.glob("*.py"):
        if path.name in ("nfq.py", "fqe.py", "model_ope.py"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            assert not any(n == "jax" or n.startswith("jax.") for n in names), f"{path.name} imports jax"
