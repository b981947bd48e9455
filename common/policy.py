"""The one policy network (DESIGN.md §4; paper Table "Parameters for Neural Networks").

``Linear(24,h) → LayerNorm → ReLU → Linear(h,h) → LayerNorm → ReLU → Linear(h,1) → 3·tanh``: the
output lies in the acceleration range [−3, 3] m/s² by construction. The edge trainer trains it in
torch, the aggregator checks shapes against it, and the vehicle interactor runs :class:`NumpyPolicy`,
the same forward pass in numpy, every 0.1 s step (no torch on that path).

State layout (d = 24, fixed by the wire format): ego [position = signed distance to the intersection
centre (m; 150 at entry, decreasing), velocity (m/s), acceleration (m/s²), last action (m/s²)], then
5 neighbours × [gap = neighbour's projected position − ego position (m; 200 when absent), velocity,
acceleration, last action]. The network divides its input by :data:`FEATURE_SCALE` (a fixed constant,
not trained and not part of the wire weights) so every feature is O(1).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

from common.codec import check_shapes, wire_to_arrays, weights_to_wire
from common.messages import STATE_DIM, WireWeights

ACTION_SCALE = 3.0  # = a_max = −a_min (m/s²)
LAYER_NORM_EPS = 1e-5
_VEHICLE_SCALE = (150.0, 13.0, 3.0, 3.0)  # position or gap (m), velocity (m/s), acceleration, action (m/s²)
FEATURE_SCALE = np.tile(np.asarray(_VEHICLE_SCALE, dtype=np.float32), STATE_DIM // len(_VEHICLE_SCALE))
FEATURE_SCALE.setflags(write=False)


def expected_shapes(hidden: int = 64) -> dict[str, tuple[int, ...]]:
    """Parameter names and shapes of :class:`PolicyNet` (what every weight set must match)."""
    return {
        "fc1.weight": (hidden, STATE_DIM), "fc1.bias": (hidden,),
        "norm1.weight": (hidden,), "norm1.bias": (hidden,),
        "fc2.weight": (hidden, hidden), "fc2.bias": (hidden,),
        "norm2.weight": (hidden,), "norm2.bias": (hidden,),
        "out.weight": (1, hidden), "out.bias": (1,),
    }


class PolicyNet(nn.Module):
    """π(s): states of shape (..., 24) to accelerations of shape (...)."""

    def __init__(self, hidden: int = 64) -> None:
        super().__init__()
        self.hidden = hidden
        self.register_buffer("inv_scale", torch.from_numpy(1.0 / FEATURE_SCALE), persistent=False)
        self.fc1, self.norm1 = nn.Linear(STATE_DIM, hidden), nn.LayerNorm(hidden, eps=LAYER_NORM_EPS)
        self.fc2, self.norm2 = nn.Linear(hidden, hidden), nn.LayerNorm(hidden, eps=LAYER_NORM_EPS)
        self.out = nn.Linear(hidden, 1)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.norm1(self.fc1(states * self.inv_scale)))
        x = torch.relu(self.norm2(self.fc2(x)))
        return ACTION_SCALE * torch.tanh(self.out(x)).squeeze(-1)


def make_policy(seed: int, hidden: int = 64) -> PolicyNet:
    """A freshly initialised policy, the same for the same seed; the global torch RNG is left alone."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return PolicyNet(hidden)


def policy_arrays(net: PolicyNet) -> dict[str, np.ndarray]:
    """The parameters as float32 numpy arrays (copies, on the CPU)."""
    return {name: t.detach().cpu().numpy().astype(np.float32) for name, t in net.state_dict().items()}


def load_arrays(net: PolicyNet, arrays: Mapping[str, np.ndarray]) -> PolicyNet:
    """Copy ``arrays`` into ``net`` in place (keeps its device and optimizer); CodecError on a shape mismatch."""
    check_shapes({n: np.shape(a) for n, a in arrays.items()}, expected_shapes(net.hidden))
    net.load_state_dict({n: torch.as_tensor(np.asarray(a, dtype=np.float32)) for n, a in arrays.items()})
    return net


def policy_to_wire(net: PolicyNet) -> WireWeights:
    return weights_to_wire(policy_arrays(net))


def policy_from_wire(wire: WireWeights, hidden: int = 64) -> PolicyNet:
    """A new policy holding exactly the received weights; CodecError unless names and shapes match."""
    return load_arrays(PolicyNet(hidden), wire_to_arrays(wire, expected_shapes(hidden)))


def _layer_norm(h: np.ndarray, gain: np.ndarray, bias: np.ndarray) -> np.ndarray:
    centred = h - h.mean(axis=1, keepdims=True)
    var = np.mean(centred * centred, axis=1, keepdims=True)
    return centred / np.sqrt(var + np.float32(LAYER_NORM_EPS)) * gain + bias


class NumpyPolicy:
    """The :class:`PolicyNet` forward pass in float32 numpy, for the vehicle interactor's per-step inference."""

    def __init__(self, weights: WireWeights | Mapping[str, np.ndarray], hidden: int = 64) -> None:
        shapes = expected_shapes(hidden)
        if isinstance(weights, WireWeights):
            arrays = wire_to_arrays(weights, shapes)
        else:
            check_shapes({n: np.shape(a) for n, a in weights.items()}, shapes)
            arrays = {n: np.asarray(a, dtype=np.float32) for n, a in weights.items()}
        # The input scaling is folded into the first layer: (x / s) W1ᵀ = x (W1 / s)ᵀ.
        self._w1 = np.ascontiguousarray((arrays["fc1.weight"] / FEATURE_SCALE).T)
        self._w2 = np.ascontiguousarray(arrays["fc2.weight"].T)
        self._w3 = np.ascontiguousarray(arrays["out.weight"][0])
        self._b1, self._b2, self._b3 = arrays["fc1.bias"], arrays["fc2.bias"], np.float32(arrays["out.bias"][0])
        self._n1 = (arrays["norm1.weight"], arrays["norm1.bias"])
        self._n2 = (arrays["norm2.weight"], arrays["norm2.bias"])

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """Actions of shape (n,) for states of shape (n, 24) (or (24,), giving shape (1,))."""
        x = np.atleast_2d(np.asarray(states, dtype=np.float32))
        if x.ndim != 2 or x.shape[1] != STATE_DIM:
            raise ValueError(f"states must have shape (n, {STATE_DIM}), got {np.shape(states)}")
        h = np.maximum(_layer_norm(x @ self._w1 + self._b1, *self._n1), 0)
        h = np.maximum(_layer_norm(h @ self._w2 + self._b2, *self._n2), 0)
        return np.float32(ACTION_SCALE) * np.tanh(h @ self._w3 + self._b3)
