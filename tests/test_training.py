"""Tests for MPEN training: the episode split, learning on a toy problem, determinism, independence of the
networks that share one vmapped program, and early stopping."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpen.data.transitions import Transitions
from mpen.data.windows import Normalizer, make_windows
from mpen.models import mpen as net
from mpen.models.mpen import MPENConfig
from mpen.models.training import TrainConfig, schedule, split_by_episode, train_mpens

PAST, FUTURE = 3, 4
CFG = MPENConfig(obs_dim=1, action_dim=2, past=PAST, future=FUTURE, state_dim=3, reward_hidden=8)
TCFG = TrainConfig(learning_rate=1e-2, batch_size=64, max_epochs=5, patience=5)


def toy(seed: int, n_eps: int = 12, length: int = 40) -> Transitions:
    """z_{t+1} = a_t - 0.5 + noise (binary actions), r_t = -1 when z_{t-1} > 0 (0 at an episode's first
    row). Every target r_0..r_F is a function of the past window and the future actions, so the loss can
    go far below the 0.25 of the best constant prediction."""
    rng = np.random.default_rng(seed)
    obs, act, rew, ep = [], [], [], []
    for e in range(n_eps):
        a = rng.integers(0, 2, length)
        z = np.empty(length)
        z[0] = rng.normal()
        z[1:] = (a[:-1] - 0.5) + 0.1 * rng.normal(size=length - 1)
        r = np.zeros(length)
        r[1:] = -(z[:-1] > 0).astype(float)
        obs.append(z[:, None])
        act.append(a)
        rew.append(r)
        ep.append(np.full(length, e))
    n = n_eps * length
    return Transitions(
        np.concatenate(obs), np.concatenate(act), np.concatenate(rew), np.zeros(n, bool), np.concatenate(ep)
    )


def windows(d: Transitions):
    return make_windows(d, PAST, FUTURE, Normalizer.fit(d.obs), 2)


@pytest.fixture(scope="module")
def win_a():
    return windows(toy(0))


@pytest.fixture(scope="module")
def win_same_shape():
    return windows(toy(2))  # same number of windows as win_a


@pytest.fixture(scope="module")
def run_a(win_a):
    epochs = []
    res = train_mpens([win_a], CFG, TCFG, [0], progress=lambda e, best, active: epochs.append(e))
    return res[0], epochs


def assert_same_params(p, q, atol=1e-5):
    leaves_p, tree_p = jax.tree.flatten(p)
    leaves_q, tree_q = jax.tree.flatten(q)
    assert tree_p == tree_q
    for x, y in zip(leaves_p, leaves_q, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=atol)


INIT = jax.jit(net.init_params, static_argnums=1)
LOSS = jax.jit(net.masked_sq_error)


def val_loss_of(params, w, seed, val_fraction, train=False):
    vm = split_by_episode(w.episode, val_fraction, seed) != train
    fields = ("obs", "prev_action", "valid", "future_action", "reward", "mask")
    batch = {f: jnp.asarray(getattr(w, f)) for f in fields}
    se, wsum = LOSS(params, batch, jnp.asarray(vm.astype(np.float32)))
    return float(se / max(float(wsum), 1.0))


def train_loss_of(params, w, seed, val_fraction):
    return val_loss_of(params, w, seed, val_fraction, train=True)


# --------------------------------------------------------------------------------------------------------
# split_by_episode


def test_split_holds_out_whole_episodes_near_fraction():
    rng = np.random.default_rng(0)
    lengths = rng.integers(5, 60, 40)
    episode = np.repeat(rng.permutation(1000)[:40], lengths)
    n = len(episode)
    for frac in (0.1, 0.2, 0.5):
        vm = split_by_episode(episode, frac, seed=3)
        assert vm.dtype == bool and vm.shape == (n,)
        for e in np.unique(episode):  # whole episodes only
            assert len(np.unique(vm[episode == e])) == 1
        # episodes are added until the fraction is reached: at least frac, less than frac + one episode
        assert vm.sum() >= frac * n
        assert vm.sum() < frac * n + lengths.max()
        assert 0 < vm.sum() < n


def test_split_deterministic_by_seed():
    episode = np.repeat(np.arange(30), 10)
    a = split_by_episode(episode, 0.2, seed=1)
    b = split_by_episode(episode, 0.2, seed=1)
    np.testing.assert_array_equal(a, b)
    others = [split_by_episode(episode, 0.2, seed=s) for s in range(2, 7)]
    assert any(not np.array_equal(a, o) for o in others)
    assert a.sum() == 60  # 6 of the 30 equal episodes


def test_split_folds_hold_out_disjoint_blocks_of_the_same_order():
    """Fold 0 is the plain split; folds 0..K-1 hold out disjoint blocks of equally many whole episodes while
    K blocks fit, and wrap around beyond (every episode held out once before any twice)."""
    episode = np.repeat(np.arange(21), 7)
    plain = split_by_episode(episode, 0.2, seed=4)
    np.testing.assert_array_equal(split_by_episode(episode, 0.2, 4, fold=0), plain)
    held = [set(np.unique(episode[split_by_episode(episode, 0.2, 4, fold=k)])) for k in range(6)]
    assert all(len(h) == 5 for h in held)
    assert all(not (held[i] & held[j]) for i in range(4) for j in range(i + 1, 4))  # 4 blocks of 5 in 21
    assert len(set().union(*held[:4])) == 20
    assert len(held[4] - set().union(*held[:4])) == 1 and len(held[4]) == 5  # the 21st, then from the start
    assert set().union(*held) == set(range(21))


def test_split_edge_cases():
    # a single episode or a zero fraction: no validation rows
    assert not split_by_episode(np.zeros(10, int), 0.2, 0).any()
    assert not split_by_episode(np.repeat(np.arange(5), 4), 0.0, 0).any()
    # at least one episode always stays for training, at least one is held out
    vm = split_by_episode(np.repeat(np.arange(5), 4), 0.99, 0)
    assert vm.sum() == 16
    vm = split_by_episode(np.repeat(np.arange(50), 4), 0.001, 0)
    assert vm.sum() == 4


# --------------------------------------------------------------------------------------------------------
# train_mpens


@pytest.mark.slow
def test_loss_decreases_on_learnable_toy_problem(run_a):
    res, epochs = run_a
    assert epochs == list(range(TCFG.max_epochs))
    assert len(res.train_loss) == len(res.val_loss) == TCFG.max_epochs
    assert res.train_loss[-1] < 0.7 * res.train_loss[0]
    assert min(res.val_loss) < 0.2  # clearly below the best constant prediction (0.25)
    assert np.all(np.isfinite(res.train_loss)) and np.all(np.isfinite(res.val_loss))


def test_result_params_structure(run_a):
    res, _ = run_a
    want = jax.eval_shape(lambda: net.init_params(jax.random.PRNGKey(0), CFG))
    assert jax.tree.structure(want) == jax.tree.structure(res.params)
    for x, y in zip(jax.tree.leaves(want), jax.tree.leaves(res.params), strict=True):
        assert isinstance(y, np.ndarray) and x.shape == y.shape


def test_best_epoch_and_returned_weights(run_a, win_a):
    res, _ = run_a
    assert res.best_epoch == int(np.argmin(res.val_loss))
    # the returned weights are the ones that scored val_loss[best_epoch] on the held-out episodes
    got = val_loss_of(res.params, win_a, 0, TCFG.val_fraction)
    assert got == pytest.approx(res.val_loss[res.best_epoch], rel=1e-4)
    # and the result names the episodes it held out
    held = np.unique(win_a.episode[split_by_episode(win_a.episode, TCFG.val_fraction, 0)])
    assert res.held_out == tuple(held) and 0 < len(held) < len(np.unique(win_a.episode))


def test_without_held_out_episodes_the_training_rows_decide_the_epoch(win_a):
    """val_fraction 0 (`mpen fit --val-fraction 0`): every episode is trained on, and the epoch kept is the
    one of lowest loss on all of them, with exactly the weights that scored it."""
    res = train_mpens([win_a], CFG, dataclasses.replace(TCFG, val_fraction=0.0), [0])[0]
    assert res.held_out == ()
    assert res.best_epoch == int(np.argmin(res.val_loss))
    got = train_loss_of(res.params, win_a, 0, 0.0)  # every row is a training row
    assert got == pytest.approx(res.val_loss[res.best_epoch], rel=1e-4)


def test_same_seed_same_result(run_a, win_a):
    again = train_mpens([win_a], CFG, TCFG, [0])[0]
    first, _ = run_a
    assert again.train_loss == first.train_loss
    assert again.val_loss == first.val_loss
    assert again.best_epoch == first.best_epoch
    assert_same_params(again.params, first.params, atol=0)


@pytest.mark.slow
def test_result_independent_of_batch_partner_same_shape(run_a, win_a, win_same_shape):
    both = train_mpens([win_a, win_same_shape], CFG, TCFG, [0, 1])
    alone, _ = run_a
    assert_same_params(both[0].params, alone.params)
    np.testing.assert_allclose(both[0].val_loss, alone.val_loss, rtol=1e-5)
    # and the partner network really is a different one
    assert not np.allclose(both[1].params["past"]["out"]["w"], alone.params["past"]["out"]["w"])


def test_result_independent_of_batch_partner_other_size(run_a, win_a):
    bigger = windows(toy(1, n_eps=20))
    both = train_mpens([win_a, bigger], CFG, TCFG, [0, 1])
    alone, _ = run_a
    assert_same_params(both[0].params, alone.params)


@pytest.mark.slow
def test_early_stopping_respects_patience(win_a, win_same_shape):
    """With a zero learning rate the validation loss never improves after epoch 0: every network stops
    after exactly patience + 1 epochs and keeps the epoch-0 (initial) weights."""
    tcfg = TrainConfig(batch_size=64, max_epochs=50, patience=2)
    object.__setattr__(tcfg, "learning_rate", 0.0)  # frozen weights: the settings refuse it from a user
    calls = []
    res = train_mpens(
        [win_a, win_same_shape],
        CFG,
        tcfg,
        [0, 1],
        progress=lambda e, best, active: calls.append(
            (e, np.asarray(best).copy(), np.asarray(active).copy())
        ),
    )
    assert [c[0] for c in calls] == [0, 1, 2]
    np.testing.assert_array_equal(calls[0][2], [True, True])
    np.testing.assert_array_equal(calls[-1][2], [False, False])
    for r, w, seed in zip(res, [win_a, win_same_shape], [0, 1], strict=True):
        assert r.best_epoch == 0
        assert len(r.train_loss) == len(r.val_loss) == tcfg.patience + 1
        assert len(set(r.val_loss)) == 1  # nothing moved
        # history lengths are consistent with best_epoch
        assert len(r.val_loss) == min(tcfg.max_epochs, r.best_epoch + tcfg.patience + 1)
        init = INIT(jax.vmap(jax.random.split)(jax.random.PRNGKey(seed)[None])[0, 0], CFG)
        assert_same_params(r.params, init, atol=1e-6)
        assert val_loss_of(r.params, w, seed, tcfg.val_fraction) == pytest.approx(r.val_loss[0], rel=1e-4)
        # the training loss, summed over the epoch's minibatches, is the loss of every training row once
        assert train_loss_of(r.params, w, seed, tcfg.val_fraction) == pytest.approx(r.train_loss[0], rel=1e-4)
    np.testing.assert_allclose(calls[-1][1], [r.val_loss[0] for r in res], rtol=1e-6)


def test_train_mpens_rejects_seed_count_mismatch(win_a):
    with pytest.raises(ValueError, match="one seed per dataset"):
        train_mpens([win_a], CFG, TCFG, [0, 1])
    with pytest.raises(ValueError, match="one split seed"):
        train_mpens([win_a], CFG, TCFG, [0], split_seeds=[0, 1])


def test_unknown_optimizer_rejected(win_a):
    with pytest.raises(ValueError, match="unknown optimizer"):
        train_mpens([win_a], CFG, TrainConfig(optimizer="rmsprop", max_epochs=1), [0])


@pytest.mark.slow
def test_parallel_batches_give_the_same_networks():
    """workers=2 trains two vmapped batches in threads; each network must come out exactly as in one batch."""
    rng = np.random.default_rng(5)
    sets = []
    for _ in range(2):
        n = 240
        term = np.zeros(n, bool)
        term[39::40] = True
        data = Transitions(
            rng.normal(size=(n, 2)),
            rng.integers(0, 3, n),
            -term.astype(float),
            term,
            np.repeat(np.arange(n // 40), 40),
        )
        sets.append(make_windows(data, 2, 3, Normalizer.fit(data.obs), 3))
    cfg = MPENConfig(obs_dim=2, action_dim=3, past=2, future=3, state_dim=2, reward_hidden=4)
    tcfg = TrainConfig(batch_size=32, max_epochs=3, patience=2)
    one = train_mpens(sets, cfg, tcfg, [1, 2], workers=1)
    two = train_mpens(sets, cfg, tcfg, [1, 2], workers=2)
    for a, b in zip(one, two, strict=True):
        assert a.best_epoch == b.best_epoch and a.val_loss == pytest.approx(b.val_loss, rel=1e-6)
        for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------------------------------------
# the learning-rate schedule


def test_cosine_schedule_values():
    tcfg = TrainConfig(learning_rate=0.02, max_epochs=10, lr_schedule="cosine", final_lr=0.1)
    f = schedule(tcfg, 7)
    assert float(f(0)) == pytest.approx(0.02)
    assert float(f(35)) == pytest.approx(0.02 * (0.1 + 0.9 * 0.5), rel=1e-5)  # half way: the mean
    assert float(f(70)) == pytest.approx(0.002, rel=1e-5)
    assert float(f(1000)) == pytest.approx(0.002, rel=1e-5)  # stays at the end value
    assert schedule(TrainConfig(learning_rate=0.02), 7) == 0.02
    with pytest.raises(ValueError, match="lr_schedule must be one of constant, cosine, got 'step'"):
        TrainConfig(lr_schedule="step")


@pytest.mark.parametrize(
    ("given", "match"),
    [
        ({"max_epochs": 0}, "max_epochs must be at least 1"),
        ({"batch_size": 0}, "batch_size must be at least 1"),
        ({"learning_rate": float("inf")}, "learning_rate must be positive and finite"),
        ({"val_fraction": 1.0}, r"val_fraction must be in \[0, 1\)"),
        ({"grad_clip": 0.0}, "grad_clip must be positive"),
        ({"final_lr": 2.0}, r"final_lr must be in \[0, 1\]"),
        ({"val_split": "folds", "val_fraction": 0.0}, "val_split folds needs val_fraction > 0"),
    ],
)
def test_training_settings_check_their_fields(given, match):
    """Every field is checked where the settings are made (mpen reproduce's --set as well as mpen fit)."""
    with pytest.raises(ValueError, match=match):
        TrainConfig(**given)


def _epoch_moves(win, tcfg: TrainConfig, epochs: int) -> list[float]:
    """How far the weights move in each epoch (the sum of absolute changes), through the epoch function."""
    from mpen.models.training import BATCH_FIELDS, _optimizer, _val_rows, make_epoch_fn, steps_per_epoch

    n = len(win)
    data = {f: jnp.asarray(getattr(win, f))[None] for f in BATCH_FIELDS}
    train_w = jnp.asarray(~split_by_episode(win.episode, 0.2, 0), jnp.float32)[None]
    n_train = int(train_w.sum())
    params = jax.vmap(net.init_params, in_axes=(0, None))(jax.random.PRNGKey(0)[None], CFG)
    state = jax.vmap(_optimizer(tcfg, steps_per_epoch(tcfg, n_train)).init)(params)
    fn = make_epoch_fn(tcfg, n, n_train)
    moves = []
    for e in range(epochs):
        val = _val_rows(np.asarray(1.0 - train_w))
        new, state, _, _ = fn(params, state, data, train_w, *val, jax.random.PRNGKey(e)[None])
        moves.append(
            sum(
                float(jnp.abs(a - b).sum())
                for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(params), strict=True)
            )
        )
        params = new
    return moves


def test_cosine_schedule_slows_training_down_to_its_end(win_a):
    """Adam's steps are about the step size long: under the cosine schedule (to 0 over 3 epochs) the first
    epoch moves the weights about as far as at a constant step size, the last epoch a small fraction."""
    base = dataclasses.replace(TCFG, max_epochs=3)
    const = _epoch_moves(win_a, base, 3)
    cos = _epoch_moves(win_a, dataclasses.replace(base, lr_schedule="cosine", final_lr=0.0), 3)
    assert cos[0] / const[0] > 0.75
    assert cos[2] / const[2] < 0.3


def test_later_training_fields_stay_out_of_old_records():
    assert set(TrainConfig().to_dict()) == {
        "learning_rate",
        "batch_size",
        "max_epochs",
        "patience",
        "grad_clip",
        "val_fraction",
        "optimizer",
    }
    tcfg = TrainConfig(lr_schedule="cosine", final_lr=0.05, horizon_decay=0.5, weight_decay=1e-3)
    assert TrainConfig.from_dict(tcfg.to_dict()) == tcfg
    assert set(tcfg.to_dict()) - set(TrainConfig().to_dict()) == {
        "lr_schedule",
        "final_lr",
        "horizon_decay",
        "weight_decay",
    }
    assert TrainConfig.from_dict(TrainConfig().to_dict()) == TrainConfig()


# --------------------------------------------------------------------------------------------------------
# horizon weights


def _np_horizon_mse(params, w, rows) -> np.ndarray:
    """Per horizon, the mean squared error over the given windows (NumPy, from the network's predictions)."""
    pred = np.asarray(
        jax.vmap(net.predict, in_axes=(None, 0, 0, 0, 0))(
            params, w.obs[rows], w.prev_action[rows], w.valid[rows], w.future_action[rows]
        ),
        np.float64,
    )
    err, m = (pred - w.reward[rows]) ** 2, w.mask[rows]
    return (err * m).sum(0) / m.sum(0)


def test_horizon_weighted_loss_matches_numpy(win_a):
    """The loss that training reports (validation, epoch 0, step size 0) is the documented one: the mean
    squared error with horizon k weighted by horizon_decay ** k."""
    tcfg = dataclasses.replace(TCFG, horizon_decay=0.5, max_epochs=1)
    object.__setattr__(tcfg, "learning_rate", 0.0)  # step size 0, which the settings refuse from a user
    (res,) = train_mpens([win_a], CFG, tcfg, [0])
    init = INIT(jax.vmap(jax.random.split)(jax.random.PRNGKey(0)[None])[0, 0], CFG)
    rows = np.flatnonzero(split_by_episode(win_a.episode, tcfg.val_fraction, 0))
    mse_k = _np_horizon_mse(init, win_a, rows)
    hw = tcfg.horizon_decay ** np.arange(FUTURE + 1)
    n_k = win_a.mask[rows].sum(0)
    want = np.sum(hw * n_k * mse_k) / np.sum(hw * n_k)
    assert want != pytest.approx(np.sum(n_k * mse_k) / n_k.sum(), rel=1e-3)  # the weighting matters
    assert res.val_loss[0] == pytest.approx(want, rel=1e-4, abs=1e-5)


@pytest.mark.parametrize("optimizer", ["adam", "sgd"])
def test_weight_decay_shrinks_weights_by_step_size_times_decay(optimizer):
    """With a zero gradient the only update is the decay: -learning_rate * weight_decay * w."""
    from mpen.models.training import _optimizer

    params = {"w": jnp.asarray([1.0, -2.0, 0.5]), "b": jnp.asarray([3.0])}
    zero = jax.tree.map(jnp.zeros_like, params)
    for wd in (0.0, 0.1):
        opt = _optimizer(TrainConfig(learning_rate=0.01, weight_decay=wd, optimizer=optimizer))
        upd, _ = opt.update(zero, opt.init(params), params)
        for k in params:
            np.testing.assert_allclose(upd[k], -0.01 * wd * params[k], rtol=1e-6, atol=1e-12)


def test_weight_average_is_the_moving_average_of_the_raw_weights_and_what_is_kept(win_a):
    """weight_average d: training goes on from the raw weights (the same as without averaging), the state
    carries a_k = d_k a_{k-1} + (1 - d_k) p_k with d_k = min(d, (1 + k) / (10 + k)) (checked in float64
    against the raw trajectory, one update per epoch), and train_mpens keeps the average of its best epoch."""
    from mpen.models.training import BATCH_FIELDS, _val_rows, init_train_state, make_epoch_fn

    n = len(win_a)  # one minibatch of every row: the update does not depend on the order
    raw_cfg = dataclasses.replace(TCFG, batch_size=n, max_epochs=6, patience=6)
    avg_cfg = dataclasses.replace(raw_cfg, weight_average=0.9)
    data = {f: jnp.asarray(getattr(win_a, f))[None] for f in BATCH_FIELDS}
    train_w = jnp.asarray(~split_by_episode(win_a.episode, 0.2, 0), jnp.float32)[None]
    val = _val_rows(np.asarray(1.0 - train_w))
    init_key = jax.random.split(jax.random.PRNGKey(0))[0]  # train_mpens's initialization of seed 0
    p0 = jax.vmap(net.init_params, in_axes=(0, None))(init_key[None], CFG)
    runs = {}
    for name, cfg in (("raw", raw_cfg), ("avg", avg_cfg)):
        fn = make_epoch_fn(cfg, n, int(train_w.sum()))
        params, state, traj, states = p0, jax.vmap(lambda p, c=cfg: init_train_state(c, p))(p0), [], []
        for e in range(6):
            params, state, _, _ = fn(params, state, data, train_w, *val, jax.random.PRNGKey(e)[None])
            traj.append(params)
            states.append(state)
        runs[name] = (traj, states)
    expect = jax.tree.map(lambda x: np.asarray(x, np.float64), p0)
    averages = []
    for k, (raw, avg_params, state) in enumerate(
        zip(runs["raw"][0], runs["avg"][0], runs["avg"][1], strict=True)
    ):
        for x, y in zip(jax.tree.leaves(raw), jax.tree.leaves(avg_params), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)  # the raw weights go on unaveraged
        d = min(0.9, (1 + k) / (10 + k))
        expect = jax.tree.map(lambda a, p, d=d: d * a + (1 - d) * np.asarray(p, np.float64), expect, raw)
        averages.append(expect)
        for x, y in zip(jax.tree.leaves(state[1]), jax.tree.leaves(expect), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)
        assert float(state[2][0]) == k + 1
    (kept,) = train_mpens([win_a], CFG, avg_cfg, [0])
    best = averages[kept.best_epoch]
    for x, y in zip(jax.tree.leaves(kept.params), jax.tree.leaves(best), strict=True):
        np.testing.assert_allclose(x, np.asarray(y)[0], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="weight_average"):
        TrainConfig(weight_average=1.0)
