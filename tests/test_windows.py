"""Tests for Transitions validation and the MPEN training windows, against a brute-force Python loop."""

from __future__ import annotations

import numpy as np
import pytest

from mpen.data.transitions import Transitions
from mpen.data.windows import Normalizer, encode_actions, make_windows

PAST, FUTURE, N_ACTIONS = 3, 4, 3


def make_transitions(
    lengths: list[int],
    terminal_end: list[bool],
    ids: list[int] | None = None,
    seed: int = 0,
    obs_dim: int = 2,
    continuous: int = 0,
) -> Transitions:
    """Random episodes of the given lengths; an episode with terminal_end=True fails at its last row."""
    rng = np.random.default_rng(seed)
    ids = list(range(len(lengths))) if ids is None else ids
    n = sum(lengths)
    episode = np.concatenate([np.full(n_i, e) for n_i, e in zip(lengths, ids, strict=True)])
    terminal = np.zeros(n, bool)
    ends = np.cumsum(lengths) - 1
    terminal[ends[np.asarray(terminal_end)]] = True
    obs = rng.normal(size=(n, obs_dim)) * [1.0, 3.0][:obs_dim] + [0.5, -2.0][:obs_dim]
    action = rng.normal(size=(n, continuous)) if continuous else rng.integers(0, N_ACTIONS, n)
    reward = np.where(terminal, -1.0, 0.0) + 0.1 * rng.normal(size=n)
    return Transitions(obs, action, reward, terminal, episode)


# Episodes: a long failing one, a truncated one, a failing episode of one row, a truncated one-row
# episode, a short failing one and a long truncated one; ids deliberately not in sorted order.
LENGTHS = [9, 6, 1, 1, 3, 11]
TERMINAL_END = [True, False, True, False, True, False]
IDS = [7, 3, 11, 0, 5, 2]


@pytest.fixture(scope="module")
def data() -> Transitions:
    return make_transitions(LENGTHS, TERMINAL_END, IDS)


def brute_force_windows(data: Transitions, past, future, norm, n_actions, reward_scale=(0.0, 1.0)):
    """Plain-Python construction of the window arrays from the module docstring's definition."""
    n = data.n
    # episode boundaries by scanning
    start_of, end_of = np.zeros(n, int), np.zeros(n, int)
    s = 0
    for t in range(n):
        if t > 0 and data.episode[t] != data.episode[t - 1]:
            s = t
        start_of[t] = s
    e = n
    for t in range(n - 1, -1, -1):
        if t < n - 1 and data.episode[t] != data.episode[t + 1]:
            e = t + 1
        end_of[t] = e

    def enc(a):
        if n_actions is None:
            return np.asarray(a, np.float64).reshape(-1)
        v = np.zeros(n_actions)
        v[int(a)] = 1.0
        return v

    a_dim = n_actions if n_actions is not None else data.action.reshape(n, -1).shape[1]
    z_dim = data.obs_dim
    obs = np.zeros((n, past + 1, z_dim))
    prev = np.zeros((n, past + 1, a_dim))
    valid = np.zeros((n, past + 1))
    f_act = np.zeros((n, future + 1, a_dim))
    rew = np.zeros((n, future + 1))
    mask = np.zeros((n, future + 1))
    offset, scale = reward_scale
    for t in range(n):
        for k in range(past + 1):
            src = t + k - past
            if src >= start_of[t]:
                obs[t, k] = (data.obs[src] - norm.mean) / norm.std
                valid[t, k] = 1.0
                if src - 1 >= start_of[t]:
                    prev[t, k] = enc(data.action[src - 1])
        failed = False
        for j in range(future + 1):
            idx = t + j
            if idx >= end_of[t] or failed:
                break
            mask[t, j] = 1.0
            rew[t, j] = (data.reward[idx] - offset) / scale
            f_act[t, j] = enc(data.action[idx])
            failed = bool(data.terminal[idx])
    return obs, prev, valid, f_act, rew, mask


def assert_windows_equal(w, ref):
    obs, prev, valid, f_act, rew, mask = ref
    np.testing.assert_allclose(w.obs, obs, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(w.prev_action, prev, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(w.valid, valid)
    np.testing.assert_allclose(w.future_action, f_act, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(w.reward, rew, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(w.mask, mask)


# --------------------------------------------------------------------------------------------------------
# Transitions validation


def _args(n=5):
    return dict(
        obs=np.zeros((n, 2)),
        action=np.zeros(n, int),
        reward=np.zeros(n),
        terminal=np.zeros(n, bool),
        episode=np.zeros(n, int),
    )


def test_transitions_valid_batch_properties(data):
    assert data.n == sum(LENGTHS)
    assert data.obs_dim == 2
    assert not data.continuous_actions
    np.testing.assert_array_equal(data.episode_starts, np.r_[0, np.cumsum(LENGTHS)[:-1]])
    np.testing.assert_array_equal(data.position, np.concatenate([np.arange(n) for n in LENGTHS]))


@pytest.mark.parametrize("field", ["obs", "reward"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_transitions_rejects_non_finite(field, bad):
    args = _args()
    args[field] = args[field].astype(float)
    args[field][(2,) + (0,) * (args[field].ndim - 1)] = bad
    with pytest.raises(ValueError, match=f"{field} contains NaN or inf"):
        Transitions(**args)


def test_transitions_rejects_non_finite_continuous_action():
    args = _args()
    args["action"] = np.zeros((5, 2))
    args["action"][1, 1] = np.nan
    with pytest.raises(ValueError, match="action contains NaN"):
        Transitions(**args)


def test_transitions_rejects_non_contiguous_episodes():
    args = _args()
    args["episode"] = np.array([0, 0, 1, 1, 0])
    with pytest.raises(ValueError, match="contiguous"):
        Transitions(**args)


def test_transitions_accepts_unsorted_but_contiguous_ids():
    args = _args()
    args["episode"] = np.array([4, 4, 1, 1, 9])
    t = Transitions(**args)
    np.testing.assert_array_equal(t.episode_starts, [0, 2, 4])
    np.testing.assert_array_equal(t.position, [0, 1, 0, 1, 0])


def test_transitions_rejects_terminal_not_last():
    args = _args()
    args["episode"] = np.array([0, 0, 0, 1, 1])
    args["terminal"] = np.array([False, True, False, False, False])
    with pytest.raises(ValueError, match="terminal row must be the last row"):
        Transitions(**args)
    # the same flag on the episode's last row is fine
    args["terminal"] = np.array([False, False, True, False, True])
    Transitions(**args)


@pytest.mark.parametrize("field", ["action", "reward", "terminal", "episode"])
def test_transitions_rejects_length_mismatch(field):
    args = _args()
    args[field] = args[field][:-1]
    with pytest.raises(ValueError, match=f"{field} has 4 rows, obs has 5"):
        Transitions(**args)


def test_transitions_rejects_bad_dimensions():
    args = _args()
    args["obs"] = np.zeros(5)
    with pytest.raises(ValueError, match="obs must be 2-D"):
        Transitions(**args)
    args = _args()
    args["action"] = np.zeros((5, 1, 1))
    with pytest.raises(ValueError, match="action must be 1-D"):
        Transitions(**args)
    args = _args()
    args["reward"] = np.zeros((5, 1))
    with pytest.raises(ValueError, match="must be 1-D"):
        Transitions(**args)


def test_select_and_concatenate(data):
    part = data.select_episodes(np.array([3, 5]))
    np.testing.assert_array_equal(np.unique(part.episode), [3, 5])
    assert part.n == 6 + 3
    both = Transitions.concatenate([part, part])
    assert both.n == 2 * part.n
    # the two copies are distinct episodes after renumbering
    assert len(both.episode_starts) == 4
    assert len(np.unique(both.episode)) == 4
    np.testing.assert_array_equal(both.obs, np.concatenate([part.obs, part.obs]))


# --------------------------------------------------------------------------------------------------------
# make_windows against the brute-force reference


def test_make_windows_matches_brute_force(data):
    norm = Normalizer.fit(data.obs)
    w = make_windows(data, PAST, FUTURE, norm, N_ACTIONS)
    assert len(w) == data.n
    assert w.obs.shape == (data.n, PAST + 1, 2)
    assert w.prev_action.shape == (data.n, PAST + 1, N_ACTIONS)
    assert w.future_action.shape == (data.n, FUTURE + 1, N_ACTIONS)
    for arr in (w.obs, w.prev_action, w.valid, w.future_action, w.reward, w.mask):
        assert arr.dtype == np.float32
    np.testing.assert_array_equal(w.episode, data.episode)
    assert_windows_equal(w, brute_force_windows(data, PAST, FUTURE, norm, N_ACTIONS))


def test_make_windows_larger_random_dataset():
    rng = np.random.default_rng(5)
    lengths = list(rng.integers(1, 12, 25))
    term = list(rng.random(25) < 0.6)
    d = make_transitions(lengths, term, seed=3)
    norm = Normalizer.fit(d.obs)
    for past, future in [(PAST, FUTURE), (0, 0), (5, 1)]:
        w = make_windows(d, past, future, norm, N_ACTIONS)
        assert_windows_equal(w, brute_force_windows(d, past, future, norm, N_ACTIONS))


def test_make_windows_padding_and_mask_by_hand(data):
    """Spot checks spelled out on the first episode (9 rows, terminal at its last row)."""
    norm = Normalizer.fit(data.obs)
    w = make_windows(data, PAST, FUTURE, norm, N_ACTIONS)
    # first row of an episode: only the present slot is valid and its previous action is zero
    np.testing.assert_array_equal(w.valid[0], [0, 0, 0, 1])
    np.testing.assert_array_equal(w.prev_action[0], np.zeros((PAST + 1, N_ACTIONS)))
    np.testing.assert_array_equal(w.obs[0, :PAST], 0.0)
    # second row: the previous action of the present slot is the one-hot of a_0
    np.testing.assert_array_equal(w.valid[1], [0, 0, 1, 1])
    np.testing.assert_array_equal(w.prev_action[1, -1], np.eye(N_ACTIONS)[data.action[0]])
    np.testing.assert_array_equal(w.prev_action[1, -2], 0.0)
    # row 6 of the failing 9-row episode: steps 6, 7, 8 exist (8 is the failing step, kept), then 0
    np.testing.assert_array_equal(w.mask[6], [1, 1, 1, 0, 0])
    assert w.reward[6, 2] == pytest.approx(data.reward[8], abs=1e-6)
    np.testing.assert_array_equal(w.reward[6, 3:], 0.0)
    np.testing.assert_array_equal(w.future_action[6, 3:], 0.0)
    # truncated 6-row episode (rows 9..14): row 12 sees steps 12, 13, 14 then the end of the data
    np.testing.assert_array_equal(w.mask[12], [1, 1, 1, 0, 0])
    # one-row failing episode (row 15): only its own step; one-row truncated episode (row 16) likewise
    np.testing.assert_array_equal(w.mask[15], [1, 0, 0, 0, 0])
    np.testing.assert_array_equal(w.mask[16], [1, 0, 0, 0, 0])
    np.testing.assert_array_equal(w.valid[16], [0, 0, 0, 1])


def test_windows_never_mix_episodes():
    """Observations carry their episode id and row; every valid past slot and kept future step must come
    from the present row's own episode, in time order."""
    rng = np.random.default_rng(1)
    lengths = list(rng.integers(1, 9, 30))
    term = list(rng.random(30) < 0.5)
    n = sum(lengths)
    episode = np.repeat(np.arange(30), lengths)
    terminal = np.zeros(n, bool)
    terminal[(np.cumsum(lengths) - 1)[np.asarray(term)]] = True
    obs = np.stack([episode.astype(float), np.arange(n, dtype=float)], axis=1)
    d = Transitions(obs, np.arange(n) % N_ACTIONS, np.arange(n, dtype=float), terminal, episode)
    w = make_windows(d, PAST, FUTURE, Normalizer(np.zeros(2), np.ones(2)), N_ACTIONS)
    for t in range(n):
        ep_rows = np.flatnonzero(episode == episode[t])
        for k in range(PAST + 1):
            if w.valid[t, k]:
                assert w.obs[t, k, 0] == episode[t]
                assert w.obs[t, k, 1] == t + k - PAST
            else:
                np.testing.assert_array_equal(w.obs[t, k], 0.0)
        kept = np.flatnonzero(w.mask[t])
        np.testing.assert_array_equal(kept, np.arange(len(kept)))  # a prefix
        # the rewards are row indices: kept steps are exactly rows t..t+len-1 of the same episode
        np.testing.assert_array_equal(w.reward[t, kept], t + kept)
        assert t + len(kept) - 1 <= ep_rows[-1]
        assert len(kept) == min(FUTURE + 1, ep_rows[-1] - t + 1)


def test_reward_scale_applied(data):
    norm = Normalizer.fit(data.obs)
    scale = (0.5, 2.0)
    w = make_windows(data, PAST, FUTURE, norm, N_ACTIONS, reward_scale=scale)
    ref = brute_force_windows(data, PAST, FUTURE, norm, N_ACTIONS, reward_scale=scale)
    np.testing.assert_allclose(w.reward, ref[4], rtol=1e-6, atol=1e-6)
    # the present step's target of every row is (r - 0.5) / 2
    np.testing.assert_allclose(w.reward[:, 0], (data.reward - 0.5) / 2.0, rtol=1e-6, atol=1e-6)
    # masked steps stay exactly zero, not (0 - offset) / scale
    assert np.all(w.reward[w.mask == 0] == 0.0)


def test_continuous_actions():
    d = make_transitions(LENGTHS, TERMINAL_END, IDS, seed=2, continuous=2)
    assert d.continuous_actions
    norm = Normalizer.fit(d.obs)
    w = make_windows(d, PAST, FUTURE, norm, None)
    assert w.prev_action.shape == (d.n, PAST + 1, 2)
    assert w.future_action.shape == (d.n, FUTURE + 1, 2)
    assert_windows_equal(w, brute_force_windows(d, PAST, FUTURE, norm, None))
    np.testing.assert_allclose(w.future_action[:, 0], d.action, rtol=1e-6)


def test_windows_take(data):
    w = make_windows(data, PAST, FUTURE, Normalizer.fit(data.obs), N_ACTIONS)
    rows = np.array([4, 0, 17])
    sub = w.take(rows)
    assert len(sub) == 3
    np.testing.assert_array_equal(sub.obs, w.obs[rows])
    np.testing.assert_array_equal(sub.mask, w.mask[rows])
    np.testing.assert_array_equal(sub.episode, data.episode[rows])
    o, a, v = sub.past()
    np.testing.assert_array_equal(o, w.obs[rows])
    np.testing.assert_array_equal(a, w.prev_action[rows])
    np.testing.assert_array_equal(v, w.valid[rows])


# --------------------------------------------------------------------------------------------------------
# Normalizer and encode_actions


def test_normalizer_fit_apply_inverse_roundtrip():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 3)) * [1.0, 10.0, 0.01] + [5.0, -3.0, 0.2]
    x[:, 1] = 7.0  # a constant column: std falls back to 1
    norm = Normalizer.fit(x)
    np.testing.assert_allclose(norm.mean, x.mean(0))
    np.testing.assert_allclose(norm.std[[0, 2]], x.std(0)[[0, 2]])
    assert norm.std[1] == 1.0
    z = norm(x)
    assert z.dtype == np.float32
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(z[:, [0, 2]].std(0), 1.0, atol=1e-5)
    np.testing.assert_array_equal(z[:, 1], 0.0)
    np.testing.assert_allclose(norm.inverse(z), x, rtol=1e-6, atol=1e-6)
    back = Normalizer.from_dict(norm.to_dict())
    np.testing.assert_array_equal(back.mean, norm.mean)
    np.testing.assert_array_equal(back.std, norm.std)
    np.testing.assert_array_equal(back(x), z)


def test_normalizer_dict_is_json_plain():
    import json

    norm = Normalizer.fit(np.arange(12.0).reshape(6, 2))
    d = json.loads(json.dumps(norm.to_dict()))
    assert set(d) == {"mean", "std"}
    np.testing.assert_allclose(Normalizer.from_dict(d).mean, [5.0, 6.0])


def test_encode_actions_one_hot_and_continuous():
    np.testing.assert_array_equal(encode_actions(np.array([2, 0, 1]), 3), np.eye(3)[[2, 0, 1]])
    c = encode_actions(np.array([[0.5, -1.0], [2.0, 3.0]]), None)
    assert c.dtype == np.float32
    np.testing.assert_array_equal(c, [[0.5, -1.0], [2.0, 3.0]])
    # a 1-D continuous action becomes one column
    assert encode_actions(np.array([0.1, 0.2, 0.3]), None).shape == (3, 1)


@pytest.mark.parametrize("labels", [[0, 3], [-1, 0], [5]])
def test_encode_actions_rejects_out_of_range(labels):
    with pytest.raises(ValueError, match=r"integers in \[0, 3\)"):
        encode_actions(np.array(labels), 3)


def test_encode_actions_rejects_2d_discrete():
    with pytest.raises(ValueError, match="discrete actions"):
        encode_actions(np.zeros((3, 2), int), 3)


def test_make_windows_rejects_out_of_range_actions(data):
    with pytest.raises(ValueError, match="discrete actions"):
        make_windows(data, PAST, FUTURE, Normalizer.fit(data.obs), 2)  # labels go up to 2


def test_encode_actions_rejects_non_integer_labels():
    with pytest.raises(ValueError):
        encode_actions(np.array([0.0, 1.5]), 3)
