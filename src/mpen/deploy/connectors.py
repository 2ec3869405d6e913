"""The MPEN's connectors in float64 NumPy, for the deployable policy (:mod:`mpen.deploy.policy`) and the mpc
controller (:mod:`mpen.deploy.mpc`): one function for one network or for M at once (weights with a leading
member
axis), no JAX."""

from __future__ import annotations

import numpy as np


def _bias(b: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``b`` broadcastable against ``x @ w``: (out,) for one network, (M, out) -> (M, 1, ..., out) for M."""
    return b.reshape(b.shape[:-1] + (1,) * (x.ndim - b.ndim) + b.shape[-1:])


def connector(p: dict, x: np.ndarray) -> np.ndarray:
    """tanh(tanh(x W_h + b_h) W + b) (+ x W_lin, the linear path of ``MPENConfig.linear_skip``); without a
    hidden layer tanh(x W + b). One network: x (..., in); M networks: weights (M, ...), x (M, ..., in)."""
    y = np.tanh(x @ p["hid"]["w"] + _bias(p["hid"]["b"], x)) if "hid" in p else x
    y = np.tanh(y @ p["out"]["w"] + _bias(p["out"]["b"], y))
    return y + x @ p["lin"]["w"] if "lin" in p else y
