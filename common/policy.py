"""The one policy network (docs/ARCHITECTURE.md, "Learning"; paper Table "Parameters for Neural Networks").

``Linear(24,h) → LayerNorm → ReLU → Linear(h,h) → LayerNorm → ReLU → Linear(h,1) → 3·tanh``: the
output lies in the acceleration range [−3, 3] m/s² by construction. This module is numpy only: the
names and shapes every weight set must match, the initial weights (:func:`initial_arrays`), and
:class:`NumpyPolicy`, the forward pass the vehicle interactor runs every 0.1 s step — so vehicles and
the aggregator never import torch. The edge trainer trains the same network in torch
(:mod:`edge_trainer.policy_net`; a test checks both forward passes agree).

Its input is one state of :mod:`common.state_layout`: by default (``state.features = reservation``) the
ego, its 4 nearest cyber-lane neighbours and the ego's slot reservation, or with ``paper`` the ego and 5
neighbours; d = 24 either way, so the network is the same. It divides its input by
:data:`~common.state_layout.FEATURE_SCALE` (fixed constants, not trained and not part of the wire
weights) so every feature is O(1); a model file says which layout its weights read.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from common.codec import check_shapes, wire_to_arrays
from common.messages import WireWeights
from common.state_layout import ACTION_SCALE, FEATURE_SCALE, STATE_DIM  # noqa: F401 (re-exported for the policies)

LAYER_NORM_EPS = 1e-5


def expected_shapes(hidden: int = 64) -> dict[str, tuple[int, ...]]:
    """Parameter names and shapes of the policy (what every weight set must match)."""
    return {
        "fc1.weight": (hidden, STATE_DIM), "fc1.bias": (hidden,),
        "norm1.weight": (hidden,), "norm1.bias": (hidden,),
        "fc2.weight": (hidden, hidden), "fc2.bias": (hidden,),
        "norm2.weight": (hidden,), "norm2.bias": (hidden,),
        "out.weight": (1, hidden), "out.bias": (1,),
    }


def initial_arrays(seed: int, hidden: int = 64) -> dict[str, np.ndarray]:
    """A fresh policy's weights, the same for the same seed: torch's default ``nn.Linear`` initialisation
    (weights and biases uniform in ±1/√fan_in) and LayerNorm's (gain 1, bias 0), drawn with numpy so
    the aggregator and the vehicles never need torch."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, shape in expected_shapes(hidden).items():
        layer, kind = name.split(".")
        if layer.startswith("norm"):
            out[name] = np.full(shape, 1.0 if kind == "weight" else 0.0, dtype=np.float32)
        else:
            fan_in = expected_shapes(hidden)[f"{layer}.weight"][1]
            bound = 1.0 / np.sqrt(fan_in)
            out[name] = rng.uniform(-bound, bound, size=shape).astype(np.float32)
    return out


def _layer_norm(h: np.ndarray, gain: np.ndarray, bias: np.ndarray) -> np.ndarray:
    centred = h - h.mean(axis=1, keepdims=True)
    var = np.mean(centred * centred, axis=1, keepdims=True)
    return centred / np.sqrt(var + np.float32(LAYER_NORM_EPS)) * gain + bias


def inference_constants(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The float32 constants of the forward pass: the layers as x @ W + b, with the input scaling folded
    into the first layer ((x / s) W1ᵀ = x (W1 / s)ᵀ, one multiply less per feature). NumpyPolicy and the
    ONNX export (deploy/export.py) both compute with exactly these numbers."""
    return {
        "w1": np.ascontiguousarray((np.asarray(arrays["fc1.weight"], dtype=np.float32) / FEATURE_SCALE).T),
        "b1": np.asarray(arrays["fc1.bias"], dtype=np.float32),
        "g1": np.asarray(arrays["norm1.weight"], dtype=np.float32), "be1": np.asarray(arrays["norm1.bias"], dtype=np.float32),
        "w2": np.ascontiguousarray(np.asarray(arrays["fc2.weight"], dtype=np.float32).T),
        "b2": np.asarray(arrays["fc2.bias"], dtype=np.float32),
        "g2": np.asarray(arrays["norm2.weight"], dtype=np.float32), "be2": np.asarray(arrays["norm2.bias"], dtype=np.float32),
        "w3": np.ascontiguousarray(np.asarray(arrays["out.weight"], dtype=np.float32)[0]),
        "b3": np.float32(arrays["out.bias"][0]),
    }


def checked_arrays(weights: WireWeights | Mapping[str, np.ndarray], hidden: int) -> dict[str, np.ndarray]:
    """float32 arrays of a weight set, its names and shapes checked against the policy's (CodecError if not)."""
    shapes = expected_shapes(hidden)
    if isinstance(weights, WireWeights):
        return wire_to_arrays(weights, shapes)
    check_shapes({n: np.shape(a) for n, a in weights.items()}, shapes)
    return {n: np.asarray(a, dtype=np.float32) for n, a in weights.items()}


class NumpyPolicy:
    """The policy's forward pass in float32 numpy, for the vehicle interactor's per-step inference."""

    def __init__(self, weights: WireWeights | Mapping[str, np.ndarray], hidden: int = 64) -> None:
        c = inference_constants(checked_arrays(weights, hidden))
        self._w1, self._w2, self._w3 = c["w1"], c["w2"], c["w3"]
        self._b1, self._b2, self._b3 = c["b1"], c["b2"], c["b3"]
        self._n1 = (c["g1"], c["be1"])
        self._n2 = (c["g2"], c["be2"])

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """Actions of shape (n,) for states of shape (n, 24) (or (24,), giving shape (1,))."""
        x = np.atleast_2d(np.asarray(states, dtype=np.float32))
        if x.ndim != 2 or x.shape[1] != STATE_DIM:
            raise ValueError(f"states must have shape (n, {STATE_DIM}), got {np.shape(states)}")
        h = np.maximum(_layer_norm(x @ self._w1 + self._b1, *self._n1), 0)
        h = np.maximum(_layer_norm(h @ self._w2 + self._b2, *self._n2), 0)
        return np.float32(ACTION_SCALE) * np.tanh(h @ self._w3 + self._b3)
