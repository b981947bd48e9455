"""Weighting strategies and the server step (docs/ARCHITECTURE.md, "Learning"; paper Eq. 6)."""

from __future__ import annotations

import math
import typing

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cloud_aggregator.strategies import (
    STRATEGIES, DensityStrategy, FitResult, MedianStrategy, SamplesStrategy, TrimmedMeanStrategy, UniformStrategy,
    clip_updates, coordinate_median, make_strategy, server_step, trimmed_mean, update_norm, weighted_average,
)
from common.config import ConfigError, FederationParams, load_config
from common.policy import initial_arrays

DENSITIES = (300, 900, 1500, 2100)
SAMPLES = (1000, 3000, 4000, 2000)


def models(n: int) -> list[dict[str, np.ndarray]]:
    return [initial_arrays(seed) for seed in range(n)]


def results() -> list[FitResult]:
    return [FitResult(f"x{i}", arrays, density=d, samples=s, train_loss=0.1)
            for i, (arrays, d, s) in enumerate(zip(models(4), DENSITIES, SAMPLES))]


def test_density_weights_are_1_3_5_7():
    np.testing.assert_allclose(DensityStrategy().weights(results()), np.array([1, 3, 5, 7]) / 16, rtol=0, atol=1e-15)


def test_uniform_and_samples_weights():
    np.testing.assert_array_equal(UniformStrategy().weights(results()), np.full(4, 0.25))
    np.testing.assert_allclose(SamplesStrategy().weights(results()), np.array(SAMPLES) / 10000, atol=1e-15)


def test_aggregate_fit_is_the_hand_computed_server_step():
    res, start = results(), initial_arrays(99)
    gamma = np.array([1, 3, 5, 7]) / 16
    for eta in (0.9, 1.0):
        outcome = DensityStrategy().aggregate_fit(start, res, server_lr=eta)
        new = outcome.arrays
        np.testing.assert_allclose(outcome.gammas, gamma, rtol=0, atol=1e-15)  # the γₙ it used, in the results' order
        assert outcome.update_norms == {r.intersection: update_norm(start, r.arrays) for r in res} and outcome.clipped == ()
        for name, w in start.items():
            target = sum(g * r.arrays[name].astype(np.float64) for g, r in zip(gamma, res))
            expected = w + eta * (target - w)
            np.testing.assert_allclose(new[name], expected, rtol=1e-6, atol=1e-7)
            assert new[name].dtype == np.float32 and new[name].shape == w.shape
    plain = UniformStrategy().aggregate_fit(start, res, server_lr=1.0).arrays
    for name, value in weighted_average([r.arrays for r in res], [1, 1, 1, 1]).items():
        np.testing.assert_array_equal(plain[name], value)  # η = 1: plain weighted averaging, exactly


def test_make_strategy():
    assert set(STRATEGIES) == {"density", "uniform", "samples", "median", "trimmed_mean"}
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


# ------------------------------------------------------------------------------ robust aggregation

def tiny(w: list[float], b: list[float]) -> dict[str, np.ndarray]:
    return {"w": np.array(w, np.float32), "b": np.array(b, np.float32)}


# per coordinate, sorted: w[0] −2 1 3 8 100 · w[1] −50 16 20 30 70 · b −1 0 4 5 9
FIVE = [tiny([1, 16], [0]), tiny([8, 20], [4]), tiny([3, 30], [-1]), tiny([100, 70], [9]), tiny([-2, -50], [5])]


def as_results(arrays_list, densities=None) -> list[FitResult]:
    densities = densities or [300.0] * len(arrays_list)
    return [FitResult(f"x{i}", a, density=d, samples=1, train_loss=0.0)
            for i, (a, d) in enumerate(zip(arrays_list, densities))]


def assert_model(out: dict[str, np.ndarray], expected: dict[str, list[float]]) -> None:
    assert set(out) == set(expected)
    for name, value in expected.items():
        assert out[name].dtype == np.float32
        np.testing.assert_allclose(out[name], np.array(value), rtol=1e-6, atol=1e-6)


def test_coordinate_median_by_hand():
    assert_model(coordinate_median(FIVE), {"w": [3, 20], "b": [4]})
    assert_model(coordinate_median(FIVE[:4]), {"w": [5.5, 25], "b": [2]})  # even N: mean of the middle two


def test_trimmed_mean_by_hand():
    assert_model(trimmed_mean(FIVE, 0.2), {"w": [(1 + 3 + 8) / 3, (16 + 20 + 30) / 3], "b": [(0 + 4 + 5) / 3]})
    assert_model(trimmed_mean(FIVE, 0.4), {"w": [3, 20], "b": [4]})  # k = 2 of 5 leaves the median
    assert_model(trimmed_mean(FIVE, 0.0), {"w": [110 / 5, 86 / 5], "b": [17 / 5]})  # β = 0: the plain mean
    # too few to trim: ⌊0.2·3⌋ = 0, so the plain mean of three
    assert_model(trimmed_mean(FIVE[:3], 0.2), {"w": [4, 22], "b": [1]})


def test_robust_strategies_take_the_server_step():
    start = tiny([0, 0], [2])
    for name, target in (("median", {"w": [3, 20], "b": [4]}), ("trimmed_mean", {"w": [4, 22], "b": [3]})):
        strategy = make_strategy(name)
        np.testing.assert_array_equal(strategy.weights(as_results(FIVE)), np.full(5, 0.2))  # logged γ: 1/N
        outcome = strategy.aggregate_fit(start, as_results(FIVE), server_lr=1.0)
        assert_model(outcome.arrays, target)
        assert outcome.gammas == (0.2,) * 5 and outcome.clipped == ()
        half = {n: [s + 0.5 * (t - s) for s, t in zip(start[n], v)] for n, v in target.items()}
        assert_model(strategy.aggregate_fit(start, as_results(FIVE), server_lr=0.5).arrays, half)
    assert make_strategy("trimmed_mean", trim_fraction=0.4).trim_fraction == 0.4


def test_norm_bound_scales_a_long_update_and_keeps_a_short_one():
    start = tiny([0, 0], [0])
    long, short = tiny([6, 0], [8]), tiny([0.6, 0], [0.8])  # ‖·‖₂ over both weights: 10 and 1
    out, clipped = clip_updates(start, [long, short], bound=2.0)
    assert clipped == [True, False]
    assert_model(out[0], {"w": [1.2, 0], "b": [1.6]})  # norm 2: the joint norm, not 2 per weight
    assert_model(out[1], {"w": [0.6, 0], "b": [0.8]})
    moved = tiny([1, 1], [1])
    out, clipped = clip_updates(moved, [tiny([7, 1], [9])], bound=2.0)  # the distance is to the global model
    assert clipped == [True]
    assert_model(out[0], {"w": [2.2, 1], "b": [2.6]})


def test_norm_bound_composes_with_density_weights():
    start = tiny([0, 0], [0])
    res = [FitResult("A", tiny([6, 0], [8]), density=300, samples=1, train_loss=0.0),
           FitResult("B", tiny([0.6, 0], [0.8]), density=900, samples=1, train_loss=0.0)]
    strategy = make_strategy("density", update_norm_bound=2.0)
    np.testing.assert_allclose(strategy.weights(res), [0.25, 0.75])
    # γ = 1/4, 3/4 of the clipped models (1.2, 0 | 1.6) and (0.6, 0 | 0.8)
    bounded = strategy.aggregate_fit(start, res, server_lr=1.0)
    assert_model(bounded.arrays, {"w": [0.75, 0], "b": [1.0]})
    assert bounded.clipped == ("A",)
    assert bounded.update_norms == pytest.approx({"A": 10.0, "B": 1.0})  # the norms before clipping
    assert_model(strategy.aggregate_fit(start, res, server_lr=0.5).arrays, {"w": [0.375, 0], "b": [0.5]})
    assert_model(make_strategy("density").aggregate_fit(start, res, 1.0).arrays, {"w": [1.95, 0], "b": [2.6]})  # unbounded
    assert make_strategy("median", update_norm_bound=100.0).aggregate_fit(start, res, 1.0).clipped == ()
    # a strategy keeps nothing between rounds: the same call gives the same outcome after another one
    again = strategy.aggregate_fit(start, res, server_lr=1.0)
    assert again.clipped == bounded.clipped and again.gammas == bounded.gammas


def test_config_strategies_and_keys_build_a_strategy():
    choices = typing.get_args(FederationParams.model_fields["strategy"].annotation)
    assert set(choices) == set(STRATEGIES)
    fed = FederationParams()
    assert (fed.trim_fraction, fed.update_norm_bound) == (0.2, None)
    for name in choices:
        strategy = make_strategy(name, trim_fraction=fed.trim_fraction, update_norm_bound=fed.update_norm_bound)
        assert strategy.name == name and strategy.update_norm_bound is None
    fed = load_config(None, ["federation.strategy=trimmed_mean", "federation.trim_fraction=0.3",
                             "federation.update_norm_bound=5.0"]).federation
    strategy = make_strategy(fed.strategy, trim_fraction=fed.trim_fraction, update_norm_bound=fed.update_norm_bound)
    assert isinstance(strategy, TrimmedMeanStrategy) and (strategy.trim_fraction, strategy.update_norm_bound) == (0.3, 5.0)
    for bad in ("federation.trim_fraction=0.5", "federation.trim_fraction=-0.1", "federation.update_norm_bound=0"):
        with pytest.raises(ConfigError):
            load_config(None, [bad])


def test_robust_rejections():
    for bad in (0.5, -0.1, 1.0, math.nan):
        with pytest.raises(ValueError, match="trim_fraction"):
            make_strategy("trimmed_mean", trim_fraction=bad)
        with pytest.raises(ValueError, match="trim_fraction"):
            trimmed_mean(FIVE, bad)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="update_norm_bound"):
            make_strategy("density", update_norm_bound=bad)
        with pytest.raises(ValueError, match="update_norm_bound"):
            clip_updates(FIVE[0], FIVE, bad)
    with pytest.raises(ValueError, match="empty list of models"):
        coordinate_median([])
    with pytest.raises(ValueError, match="empty list of models"):
        trimmed_mean([], 0.2)
    for name in ("median", "trimmed_mean"):
        with pytest.raises(ValueError, match="no results"):
            make_strategy(name, update_norm_bound=1.0).aggregate_fit(FIVE[0], [], 0.9)
    with pytest.raises(ValueError, match="shape"):
        coordinate_median([FIVE[0], tiny([1, 2, 3], [0])])
    with pytest.raises(ValueError, match="names differ"):
        clip_updates(FIVE[0], [{"w": FIVE[1]["w"]}], 1.0)


models_stack = st.integers(1, 7).flatmap(lambda n: hnp.arrays(
    np.float32, st.tuples(st.just(n), st.integers(1, 4)), elements=st.floats(-1e3, 1e3, width=32)))


@settings(max_examples=100, deadline=None)
@given(models_stack, st.floats(0, 0.49))
def test_robust_targets_lie_within_the_coordinate_range(stack, beta):
    arrays_list = [{"w": row} for row in stack]
    lo, hi = stack.min(axis=0), stack.max(axis=0)
    for out in (coordinate_median(arrays_list), trimmed_mean(arrays_list, beta)):
        assert out["w"].shape == lo.shape
        assert (lo <= out["w"]).all() and (out["w"] <= hi).all()


@settings(max_examples=100, deadline=None)
@given(hnp.arrays(np.float64, st.integers(1, 4), elements=st.floats(5, 10)),
       hnp.arrays(np.bool_, 4), hnp.arrays(np.float64, (5, 4), elements=st.floats(-0.5, 0.5)),
       st.sampled_from([-1.0, 100.0]))
def test_one_outlier_moves_the_robust_targets_only_within_the_honest_spread(magnitude, flip, noise, factor):
    k = magnitude.size
    centre = np.where(flip[:k], -magnitude, magnitude)
    honest = (centre + noise[:, :k]).astype(np.float32)  # every coordinate spreads ≤ 1 around |centre| ≥ 5
    outlier = factor * honest[0]  # sign-flipped, or 100× scaled
    arrays_list = [{"w": row} for row in honest] + [{"w": outlier}]
    densities = [300.0] * 5 + [2100.0]  # the outlier claims the busiest intersection
    honest_mean = honest.astype(np.float64).mean(axis=0)
    res = as_results(arrays_list, densities)
    start = {"w": honest_mean.astype(np.float32)}

    def distance(strategy) -> float:
        return float(np.abs(strategy.aggregate_fit(start, res, 1.0).arrays["w"] - honest_mean).max())

    for robust in (MedianStrategy(), TrimmedMeanStrategy(0.2)):
        assert distance(robust) <= 1.0 + 1e-5  # between honest values, coordinate by coordinate
    assert distance(DensityStrategy()) > 5.0  # γ = 7/12 on the outlier, |outlier − mean| ≥ 9
    bounded = DensityStrategy(update_norm_bound=2.0)  # ≥ every honest model's L2 distance (≤ √4 · 1)
    assert distance(bounded) <= 2.0 + 1e-5
    assert bounded.aggregate_fit(start, res, 1.0).clipped == ("x5",)


def test_update_norm_by_hand():
    w = {"a": np.zeros(2), "b": np.ones(1)}
    assert update_norm(w, {"a": np.array([3.0, 0.0]), "b": np.array([5.0])}) == pytest.approx(5.0)  # √(9 + 16)
    with pytest.raises(ValueError, match="shape"):
        update_norm(w, {"a": np.zeros(3), "b": np.ones(1)})
