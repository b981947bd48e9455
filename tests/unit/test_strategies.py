"""Weighting strategies and the server step (DESIGN.md §4, paper Eq. 6)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cloud_aggregator.strategies import (
    STRATEGIES, DensityStrategy, FitResult, SamplesStrategy, UniformStrategy, make_strategy, server_step,
    weighted_average,
)
from common.policy import make_policy, policy_arrays

DENSITIES = (300, 900, 1500, 2100)
SAMPLES = (1000, 3000, 4000, 2000)


def models(n: int) -> list[dict[str, np.ndarray]]:
    return [policy_arrays(make_policy(seed)) for seed in range(n)]


def results() -> list[FitResult]:
    return [FitResult(f"x{i}", arrays, density=d, samples=s, train_loss=0.1)
            for i, (arrays, d, s) in enumerate(zip(models(4), DENSITIES, SAMPLES))]


def test_density_weights_are_1_3_5_7():
    np.testing.assert_allclose(DensityStrategy().weights(results()), np.array([1, 3, 5, 7]) / 16, rtol=0, atol=1e-15)


def test_uniform_and_samples_weights():
    np.testing.assert_array_equal(UniformStrategy().weights(results()), np.full(4, 0.25))
    np.testing.assert_allclose(SamplesStrategy().weights(results()), np.array(SAMPLES) / 10000, atol=1e-15)


def test_aggregate_fit_is_the_hand_computed_server_step():
    res, start = results(), policy_arrays(make_policy(99))
    gamma = np.array([1, 3, 5, 7]) / 16
    for eta in (0.9, 1.0):
        new = DensityStrategy().aggregate_fit(start, res, server_lr=eta)
        for name, w in start.items():
            target = sum(g * r.arrays[name].astype(np.float64) for g, r in zip(gamma, res))
            expected = w + eta * (target - w)
            np.testing.assert_allclose(new[name], expected, rtol=1e-6, atol=1e-7)
            assert new[name].dtype == np.float32 and new[name].shape == w.shape
    plain = UniformStrategy().aggregate_fit(start, res, server_lr=1.0)
    for name, value in weighted_average([r.arrays for r in res], [1, 1, 1, 1]).items():
        np.testing.assert_array_equal(plain[name], value)  # η = 1: plain weighted averaging, exactly


def test_make_strategy():
    assert set(STRATEGIES) == {"density", "uniform", "samples"}
    for name in STRATEGIES:
        assert make_strategy(name).name == name
    with pytest.raises(ValueError, match="density, uniform, samples"):
        make_strategy("fedprox")


arrays_sets = st.dictionaries(
    st.sampled_from(["a", "b", "c"]),
    hnp.arrays(np.float32, hnp.array_shapes(max_dims=2, max_side=4),
               elements=st.floats(-1e3, 1e3, width=32)),
    min_size=1)


@settings(max_examples=100, deadline=None)
@given(arrays_sets, st.lists(st.floats(0.01, 1e4), min_size=1, max_size=6))
def test_average_of_identical_models_is_that_model(arrays, weights):
    out = weighted_average([arrays] * len(weights), weights)
    assert set(out) == set(arrays)
    for name, value in arrays.items():
        np.testing.assert_allclose(out[name], value, rtol=1e-6, atol=1e-6)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(0, 1e6), min_size=1, max_size=8).filter(lambda w: sum(w) > 0),
       st.sampled_from(sorted(STRATEGIES)))
def test_weights_sum_to_one(values, name):
    res = [FitResult(f"x{i}", {}, density=v, samples=int(v), train_loss=0.0) for i, v in enumerate(values)]
    if name == "samples" and sum(int(v) for v in values) == 0:
        return
    gamma = make_strategy(name).weights(res)
    assert gamma.shape == (len(values),) and (gamma >= 0).all()
    assert gamma.sum() == pytest.approx(1.0)


def test_rejections():
    a, b = models(2)
    with pytest.raises(ValueError, match="empty"):
        weighted_average([], [])
    with pytest.raises(ValueError, match="shape"):
        weighted_average([a, {**b, "out.bias": np.zeros(2, np.float32)}], [1, 1])
    with pytest.raises(ValueError, match="names differ"):
        weighted_average([a, {k: v for k, v in b.items() if k != "out.bias"}], [1, 1])
    with pytest.raises(ValueError, match="NaN"):
        weighted_average([a, {**b, "out.bias": np.array([np.nan], np.float32)}], [1, 1])
    for weights in ([1, -1], [0, 0], [1, np.nan], [1]):
        with pytest.raises(ValueError):
            weighted_average([a, b], weights)
    with pytest.raises(ValueError, match="shape"):
        server_step(a, {**b, "fc1.weight": np.zeros((3, 3), np.float32)}, 0.9)
    with pytest.raises(ValueError, match="server_lr"):
        server_step(a, b, 0.0)
    with pytest.raises(ValueError, match="no results"):
        DensityStrategy().weights([])
    twice = [FitResult("x0", a, 300, 1, 0.0), FitResult("x0", b, 900, 1, 0.0)]
    with pytest.raises(ValueError, match="more than one result"):
        DensityStrategy().aggregate_fit(a, twice, 0.9)
    with pytest.raises(ValueError, match="sum to 0"):
        DensityStrategy().weights([FitResult("x0", a, 0.0, 1, 0.0)])
