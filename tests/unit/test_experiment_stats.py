"""experiments.stats: t quantiles against published tables, intervals computed by hand, verdicts."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from experiments.stats import (
    Estimate, incomplete_beta, mean_ci, reduction, reduction_to_constant, t_cdf, t_quantile, welch, within_noise,
)

# two-sided 95 % critical values of Student's t (any statistics table)
T975 = {1: 12.7062047, 2: 4.3026527, 3: 3.1824463, 4: 2.7764451, 10: 2.2281389, 30: 2.0422725, math.inf: 1.9599640}


@pytest.mark.parametrize("df,expected", sorted(T975.items()))
def test_t_quantile_matches_the_table(df, expected):
    assert t_quantile(0.975, df) == pytest.approx(expected, abs=2e-7)
    assert t_quantile(0.025, df) == pytest.approx(-expected, abs=2e-7)


def test_t_cdf_known_values_and_symmetry():
    assert t_cdf(0.0, 3) == pytest.approx(0.5)
    assert t_cdf(1.0, 1) == pytest.approx(0.75)  # Cauchy: 1/2 + atan(1)/π
    assert t_cdf(-2.0, 5) == pytest.approx(1 - t_cdf(2.0, 5))
    assert incomplete_beta(1.0, 1.0, 0.3) == pytest.approx(0.3)  # the uniform distribution
    assert incomplete_beta(2.0, 3.0, 0.4) == pytest.approx(0.5248)  # 1 − (1−x)⁴ − 4x(1−x)³
    with pytest.raises(ValueError):
        t_cdf(1.0, 0)
    with pytest.raises(ValueError):
        t_quantile(1.0, 3)


@given(st.floats(0.01, 0.99), st.floats(0.5, 200))
def test_t_quantile_inverts_the_cdf(p, df):
    assert t_cdf(t_quantile(p, df), df) == pytest.approx(p, abs=1e-9)


def test_mean_ci_by_hand():
    est = mean_ci([1.0, 2.0, 3.0])  # sd 1, se 1/√3
    assert est.mean == 2.0 and est.n == 3 and est.df == 2
    assert est.half_width == pytest.approx(4.3026527 / math.sqrt(3), rel=1e-7)
    one = mean_ci([5.0])
    assert one.mean == 5.0 and math.isnan(one.lo) and math.isnan(one.hi)
    with pytest.raises(ValueError):
        mean_ci([])
    with pytest.raises(ValueError):
        mean_ci([1.0, math.nan])


def test_welch_by_hand():
    a, b = [1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0]
    # var a = 5/3 (se² 5/12), var b = 4 (se² 4/3); df = (5/12 + 4/3)² / ((5/12)²/3 + (4/3)²/2)
    se2 = 5 / 12 + 4 / 3
    df = se2**2 / ((5 / 12) ** 2 / 3 + (4 / 3) ** 2 / 2)
    est = welch(a, b)
    assert est.mean == pytest.approx(2.5 - 4.0) and est.df == pytest.approx(df) and est.n == 3
    assert est.half_width == pytest.approx(t_quantile(0.975, df) * math.sqrt(se2))
    assert within_noise(est) is True  # −1.5 ± ~3.9


def test_welch_exact_and_undefined_cases():
    same = welch([0.0, 0.0], [0.0, 0.0, 0.0])
    assert (same.lo, same.hi) == (0.0, 0.0) and within_noise(same) is True
    apart = welch([1.0, 1.0], [0.0, 0.0])
    assert (apart.lo, apart.hi) == (1.0, 1.0) and within_noise(apart) is False
    lone = welch([1.0], [0.0, 2.0])
    assert lone.mean == 0.0 and within_noise(lone) is None


def test_within_noise_needs_the_interval_to_hold_zero():
    assert within_noise(Estimate(1.0, 0.5, 1.5, 3)) is False
    assert within_noise(Estimate(-1.0, -1.5, -0.5, 3)) is False
    assert within_noise(Estimate(0.1, -0.1, 0.3, 3)) is True
    assert within_noise(Estimate(0.1, math.nan, math.nan, 1)) is None


def test_reductions():
    r = reduction([1.0, 1.0, 1.0], [2.0, 2.0, 2.0])  # a is half of b, no spread
    assert (r.mean, r.lo, r.hi) == (0.5, 0.5, 0.5)
    noisy = reduction([1.0, 2.0, 3.0], [4.0, 4.5, 5.0])
    d = welch([4.0, 4.5, 5.0], [1.0, 2.0, 3.0])
    assert noisy.mean == pytest.approx(1 - 2.0 / 4.5) and noisy.lo == pytest.approx(d.lo / 4.5) and noisy.hi == pytest.approx(d.hi / 4.5)
    c = reduction_to_constant([1.0, 2.0], 4.0)  # per run 0.75 and 0.5
    assert c.mean == pytest.approx(0.625) and c.half_width == pytest.approx(12.7062047 * 0.125, rel=1e-6)
    with pytest.raises(ValueError):
        reduction([1.0], [0.0])
    with pytest.raises(ValueError):
        reduction_to_constant([1.0], 0.0)
