"""Statistics over independent training runs: pure functions, no dependency beyond `math`.

Every comparison `ducf experiment` reports is over several runs (seeds), as a mean with a 95 %
confidence interval from Student's t. A difference between two variants is a difference of means with
Welch's interval (unequal variances, Welch–Satterthwaite degrees of freedom), and it is *larger than
the noise* only when that interval excludes 0. With fewer than two runs on a side there is no interval
(NaN) and no verdict (None): one run is not evidence.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

LEVEL = 0.95


@dataclass(frozen=True)
class Estimate:
    """A mean (or a difference of means) with its confidence interval [lo, hi]; NaN bounds: no interval."""

    mean: float
    lo: float
    hi: float
    n: int  # runs behind it (for a difference: the smaller side)
    df: float = math.nan  # degrees of freedom of the t quantile used

    @property
    def half_width(self) -> float:
        return (self.hi - self.lo) / 2

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Estimate:
        """From `as_dict` output, also after a JSON round trip (NaN written as null); other keys ignored."""
        nan = math.nan
        return cls(*(nan if d.get(k) is None else d[k] for k in ("mean", "lo", "hi")), int(d.get("n") or 0),
                   nan if d.get("df") is None else d["df"])


def _betacf(a: float, b: float, x: float) -> float:
    """The continued fraction of the incomplete beta function (modified Lentz, as in Numerical Recipes)."""
    tiny, qab, qap, qam = 1e-300, a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 400):
        m2 = 2 * m
        for num in (m * (b - m) * x / ((qam + m2) * (a + m2)), -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < 1e-15:
            break
    return h


def incomplete_beta(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function I_x(a, b), for a, b > 0 and 0 ≤ x ≤ 1."""
    if not (a > 0 and b > 0 and 0.0 <= x <= 1.0):
        raise ValueError(f"incomplete_beta needs a, b > 0 and x in [0, 1], got {a}, {b}, {x}")
    if x in (0.0, 1.0):
        return x
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """P(T ≤ t) for Student's t with `df` > 0 degrees of freedom (df = inf: the standard normal)."""
    if not df > 0:
        raise ValueError(f"degrees of freedom must be positive, got {df}")
    if math.isinf(df):
        return 0.5 * math.erfc(-t / math.sqrt(2.0))
    tail = 0.5 * incomplete_beta(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t >= 0 else tail


def t_quantile(p: float, df: float) -> float:
    """The t value with P(T ≤ t) = p (0 < p < 1), by bisection on `t_cdf` to 1e-12."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must lie in (0, 1), got {p}")
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        lo, hi = hi, hi * 2.0
    while hi - lo > 1e-12 * max(1.0, hi):
        mid = (lo + hi) / 2.0
        lo, hi = (mid, hi) if t_cdf(mid, df) < p else (lo, mid)
    return (lo + hi) / 2.0


def _mean_var(values: Sequence[float]) -> tuple[int, float, float]:
    xs = [float(v) for v in values]
    if not xs:
        raise ValueError("need at least one value")
    if not all(math.isfinite(v) for v in xs):
        raise ValueError(f"values must be finite, got {xs}")
    n = len(xs)
    mean = math.fsum(xs) / n
    var = math.fsum((v - mean) ** 2 for v in xs) / (n - 1) if n > 1 else math.nan
    return n, mean, var


def mean_ci(values: Sequence[float], level: float = LEVEL) -> Estimate:
    """The mean of independent runs with its Student-t confidence interval (NaN bounds for one run)."""
    n, mean, var = _mean_var(values)
    if n < 2:
        return Estimate(mean, math.nan, math.nan, n)
    half = t_quantile(0.5 + level / 2.0, n - 1) * math.sqrt(var / n)
    return Estimate(mean, mean - half, mean + half, n, float(n - 1))


def welch(a: Sequence[float], b: Sequence[float], level: float = LEVEL) -> Estimate:
    """mean(a) − mean(b) with Welch's confidence interval; NaN bounds unless both sides have ≥ 2 runs.

    Two sides without any spread give a zero-width interval at their (exact) difference."""
    na, ma, va = _mean_var(a)
    nb, mb, vb = _mean_var(b)
    diff, n = ma - mb, min(na, nb)
    if n < 2:
        return Estimate(diff, math.nan, math.nan, n)
    sa, sb = va / na, vb / nb
    se2 = sa + sb
    if se2 == 0.0:
        return Estimate(diff, diff, diff, n, math.inf)
    df = se2 * se2 / (sa * sa / (na - 1) + sb * sb / (nb - 1))
    half = t_quantile(0.5 + level / 2.0, df) * math.sqrt(se2)
    return Estimate(diff, diff - half, diff + half, n, df)


def within_noise(est: Estimate) -> bool | None:
    """Whether a difference is within the noise (its interval holds 0); None when there is no interval."""
    if math.isnan(est.lo) or math.isnan(est.hi):
        return None
    return est.lo <= 0.0 <= est.hi


def verdict(est: Estimate, lower_is_better: bool) -> str:
    """For a difference a − b: "a" or "b" (the better side, beyond the noise), "noise", or "unknown"
    (no interval)."""
    noise = within_noise(est)
    if noise is None:
        return "unknown"
    if noise:
        return "noise"
    return "a" if (est.mean < 0) == lower_is_better else "b"


def reduction(a: Sequence[float], b: Sequence[float], level: float = LEVEL) -> Estimate:
    """1 − mean(a)/mean(b) (how much lower a is than b, as a fraction of b), with the Welch interval of
    mean(b) − mean(a) divided by mean(b): mean(b)'s own uncertainty is not propagated into the divisor."""
    mb = _mean_var(b)[1]
    if mb == 0.0:
        raise ValueError("the reference mean is 0: a reduction against it is undefined")
    d = welch(b, a, level)
    return Estimate(d.mean / mb, d.lo / mb, d.hi / mb, d.n, d.df)


def reduction_to_constant(a: Sequence[float], reference: float, level: float = LEVEL) -> Estimate:
    """1 − aᵢ/reference per run, as a mean with its t interval: for a reference that does not vary between
    runs (the rule on the same held-out seeds)."""
    if reference == 0.0 or not math.isfinite(reference):
        raise ValueError(f"the reference must be finite and non-zero, got {reference}")
    return mean_ci([1.0 - float(v) / reference for v in a], level)
