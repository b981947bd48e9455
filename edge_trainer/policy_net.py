"""The policy of :mod:`common.policy` as a torch module, for training on the edge (the only tier with torch).

Same names, shapes, input scaling (:data:`common.state_layout.FEATURE_SCALE`) and output
(:data:`~common.state_layout.ACTION_SCALE`·tanh) as :class:`common.policy.NumpyPolicy`; a test checks that
their forward passes agree.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

from common.codec import check_shapes, weights_to_wire, wire_to_arrays
from common.messages import WireWeights
from common.policy import LAYER_NORM_EPS, expected_shapes, initial_arrays
from common.state_layout import ACTION_SCALE, FEATURE_SCALE, STATE_DIM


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
    """A freshly initialised policy holding :func:`common.policy.initial_arrays` (the aggregator's start);
    the global torch RNG is left alone (the module's own default initialisation would draw from it)."""
    with torch.random.fork_rng(devices=[]):
        return load_arrays(PolicyNet(hidden), initial_arrays(seed, hidden))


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
