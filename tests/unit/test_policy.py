"""The policy network: layout, bounds, exact wire round trip, and numpy inference equal to torch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.codec import CodecError, weights_to_wire
from common.policy import FEATURE_SCALE, STATE_DIM, NumpyPolicy, expected_shapes, initial_arrays
from edge_trainer.policy_net import (
    PolicyNet, load_arrays, make_policy, policy_arrays, policy_from_wire, policy_to_wire,
)


def random_states(n: int, seed: int = 0) -> np.ndarray:
    """States in the documented layout: ego position/velocity/accel/action, then 5 × gap/v/a/action."""
    rng = np.random.default_rng(seed)
    per_vehicle = lambda pos: np.c_[pos, rng.uniform(6, 13, n), rng.uniform(-3, 3, (n, 2))]
    ego = per_vehicle(rng.uniform(-5, 150, n))
    return np.hstack([ego] + [per_vehicle(rng.uniform(-200, 200, n)) for _ in range(5)]).astype(np.float32)


def perturbed(seed: int) -> PolicyNet:
    """A policy whose LayerNorm gains and biases are not the trivial 1 and 0."""
    net = make_policy(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return net


def test_layout_and_scale():
    net = PolicyNet()
    assert {n: tuple(t.shape) for n, t in net.state_dict().items()} == expected_shapes()
    assert sum(p.numel() for p in net.parameters()) == 6081
    assert STATE_DIM == 24 and FEATURE_SCALE.shape == (24,) and not FEATURE_SCALE.flags.writeable
    assert list(FEATURE_SCALE[:8]) == [150, 13, 3, 3, 150, 13, 3, 3]
    assert "inv_scale" not in net.state_dict()  # fixed scaling is not a weight


def test_make_policy_is_seeded_and_leaves_global_rng_alone():
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a, b = make_policy(5), make_policy(5)
    assert torch.equal(torch.rand(1), before)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert not torch.equal(make_policy(6).fc1.weight, a.fc1.weight)


@pytest.mark.parametrize("n", [1, 10, 200])
def test_numpy_matches_torch(n):
    net = perturbed(n)
    states = random_states(n, seed=n)
    want = net(torch.from_numpy(states)).detach().numpy()
    for weights in (policy_to_wire(net), policy_arrays(net)):
        got = NumpyPolicy(weights)(states)
        assert got.shape == (n,) and got.dtype == np.float32
        np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)


def test_output_in_action_range():
    net = make_policy(0)
    with torch.no_grad():
        net.out.weight.mul_(1e3)  # drive tanh into saturation
    states = random_states(500) * 10
    out = net(torch.from_numpy(states)).detach().numpy()
    assert np.abs(out).max() <= 3.0 and np.abs(out).max() > 2.9
    assert np.abs(NumpyPolicy(policy_to_wire(net))(states)).max() <= 3.0


def test_wire_round_trip_is_exact():
    net = perturbed(1)
    back = policy_from_wire(policy_to_wire(net))
    for name, tensor in net.state_dict().items():
        assert torch.equal(tensor, back.state_dict()[name])
    states = torch.from_numpy(random_states(20))
    assert torch.equal(net(states), back(states))


def test_load_arrays_in_place_keeps_parameters():
    net, other = make_policy(0), perturbed(2)
    param = net.fc1.weight
    load_arrays(net, policy_arrays(other))
    assert net.fc1.weight is param and torch.equal(param, other.fc1.weight)


def test_rejects_wrong_shapes():
    arrays = policy_arrays(make_policy(0))
    with pytest.raises(CodecError, match=r"weight 'fc1.weight' has shape \(64, 24\), expected \(32, 24\)"):
        policy_from_wire(weights_to_wire(arrays), hidden=32)
    arrays["fc2.weight"] = arrays["fc2.weight"][:, :63]
    with pytest.raises(CodecError, match=r"weight 'fc2.weight' has shape \(64, 63\), expected \(64, 64\)"):
        policy_from_wire(weights_to_wire(arrays))
    with pytest.raises(CodecError, match=r"missing \['out.bias'\], unexpected \['extra'\]"):
        NumpyPolicy({n: a for n, a in policy_arrays(make_policy(0)).items() if n != "out.bias"} | {"extra": np.ones(1)})


def test_numpy_policy_state_shape_checked():
    policy = NumpyPolicy(policy_arrays(make_policy(0)))
    assert policy(random_states(1)[0]).shape == (1,)
    with pytest.raises(ValueError, match=r"states must have shape \(n, 24\)"):
        policy(np.zeros((3, 23)))


def test_initial_arrays_follow_torchs_default_ranges_and_need_no_torch():
    import subprocess
    import sys

    a, b = initial_arrays(5), initial_arrays(5)
    assert all(np.array_equal(a[n], b[n]) for n in a) and not np.array_equal(initial_arrays(6)["fc1.weight"], a["fc1.weight"])
    assert np.abs(a["fc1.weight"]).max() <= 1 / np.sqrt(24) and np.abs(a["fc2.weight"]).max() <= 1 / 8
    assert (a["norm1.weight"] == 1).all() and (a["norm2.bias"] == 0).all()
    code = ("import sys, deploy.cli, common.policy, vehicle_interactor.daemon, cloud_aggregator.daemon, deploy.chaos; "
            "sys.exit('torch' in sys.modules or 'numba' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0, "a vehicle or aggregator import pulled in torch or numba"
