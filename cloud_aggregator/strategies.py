"""Weighting strategies of the cloud aggregator, Flower-style classes over pure functions.

A round's new global model is Eq. 6 read as a server step (docs/ARCHITECTURE.md, "Learning"):

    w_{r+1} = w_r + η·(Σₙ γₙ wₙ − w_r),   Σₙ γₙ = 1,

and the strategies differ only in γₙ: ``density`` is the paper's density-aware γₙ = Dₙ/ΣD (Section
III-A, Eq. 6), ``uniform`` the paper's same-proportion baseline, ``samples`` FedAvg's dₙ/d (Eqs. 4–5).
Eq. 6 as printed multiplies γₙ by dₙ/d as well; DUCF takes γₙ alone, so density weighting is
not confounded with store sizes. η = 1 is plain weighted averaging; the authors' code uses η = 0.9.

Weighted averages follow any one model as far as it strays, so a single faulty or hostile trainer can
move the global model anywhere. Two robust targets replace Σₙ γₙ wₙ: ``median``, the coordinate-wise
median, and ``trimmed_mean``, the coordinate-wise mean after dropping the ⌊β·N⌋ smallest and largest
values. Independently of the strategy, an update norm bound first pulls each wₙ back to within that L2
distance of w_r, so density weighting can be kept and still no update outweighs the bound.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

Arrays = Mapping[str, np.ndarray]
TRIM_FRACTION = 0.2  # β of trimmed_mean unless told otherwise (federation.trim_fraction's default)


@dataclass(frozen=True)
class FitResult:
    """One edge trainer's local model for a round, with what the strategies weigh it by."""

    intersection: str
    arrays: dict[str, np.ndarray]
    density: float  # Dₙ, vehicles per lane per hour
    samples: int  # dₙ, experiences in its store
    train_loss: float


@dataclass(frozen=True)
class FitOutcome:
    """What :meth:`Strategy.aggregate_fit` made of a round: the new global model w_{r+1} and what the round's
    record shows of how (γₙ in the results' order, each ‖wₙ − w_r‖₂ before any clipping, who was clipped)."""

    arrays: dict[str, np.ndarray]
    gammas: tuple[float, ...]
    update_norms: dict[str, float]
    clipped: tuple[str, ...]


def _check_like(reference: Arrays, other: Arrays, what: str) -> None:
    """ValueError unless ``other`` has exactly the names and shapes of ``reference`` and finite values."""
    if set(other) != set(reference):
        missing, extra = sorted(set(reference) - set(other)), sorted(set(other) - set(reference))
        raise ValueError(f"{what}: weight names differ (missing {missing}, unexpected {extra})")
    for name, ref in reference.items():
        array = np.asarray(other[name])
        if array.shape != np.shape(ref):
            raise ValueError(f"{what}: weight {name!r} has shape {array.shape}, expected {np.shape(ref)}")
        if not np.isfinite(array).all():
            raise ValueError(f"{what}: weight {name!r} contains NaN or inf")


def _check_models(arrays_list: Sequence[Arrays]) -> Arrays:
    """The first model, once all are checked to share its names and shapes and to be finite."""
    if len(arrays_list) == 0:
        raise ValueError("cannot aggregate an empty list of models")
    reference = arrays_list[0]
    for i, arrays in enumerate(arrays_list):
        _check_like(reference, arrays, f"model {i}")
    return reference


def _check_trim_fraction(trim_fraction: float) -> None:
    if not (math.isfinite(trim_fraction) and 0 <= trim_fraction < 0.5):
        raise ValueError(f"trim_fraction β must lie in [0, 0.5), got {trim_fraction}")


def _check_norm_bound(bound: float | None) -> None:
    if bound is not None and not (math.isfinite(bound) and bound > 0):
        raise ValueError(f"update_norm_bound must be positive and finite (or None: off), got {bound}")


def normalize(weights: Sequence[float]) -> np.ndarray:
    """Weights scaled to sum to 1; ValueError on an empty list, negative, non-finite or zero-sum weights."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or w.size == 0:
        raise ValueError("need at least one weight")
    if not np.isfinite(w).all() or (w < 0).any():
        raise ValueError(f"weights must be finite and non-negative, got {w.tolist()}")
    total = w.sum()
    if total <= 0:
        raise ValueError(f"weights sum to {total}, must be positive")
    return w / total


def weighted_average(arrays_list: Sequence[Arrays], weights: Sequence[float]) -> dict[str, np.ndarray]:
    """Σₙ γₙ wₙ with γ = weights normalized to 1, computed in float64 and returned as float32."""
    reference = _check_models(arrays_list)
    if len(weights) != len(arrays_list):
        raise ValueError(f"{len(weights)} weights for {len(arrays_list)} models")
    gamma = normalize(weights)
    return {name: sum(g * np.asarray(a[name], dtype=np.float64) for g, a in zip(gamma, arrays_list)).astype(np.float32)
            for name in reference}


def _coordinate_wise(arrays_list: Sequence[Arrays], statistic) -> dict[str, np.ndarray]:
    """``statistic`` of each weight over the models (axis 0 of their float64 stack), as float32."""
    reference = _check_models(arrays_list)
    return {name: statistic(np.stack([np.asarray(a[name], dtype=np.float64) for a in arrays_list]))
            .astype(np.float32) for name in reference}


def coordinate_median(arrays_list: Sequence[Arrays]) -> dict[str, np.ndarray]:
    """Each coordinate's median over the models (the mean of the middle two for even N)."""
    return _coordinate_wise(arrays_list, lambda stack: np.median(stack, axis=0))


def trimmed_mean(arrays_list: Sequence[Arrays], trim_fraction: float) -> dict[str, np.ndarray]:
    """Each coordinate's mean after dropping its k = ⌊β·N⌋ smallest and k largest values.

    β < 0.5 always leaves at least one value. Too few models to trim (β·N < 1, e.g. N < 5 at β = 0.2)
    gives k = 0: the plain mean, since dropping nothing is all a fraction of so few models allows.
    """
    _check_trim_fraction(trim_fraction)
    n = len(arrays_list)
    k = math.floor(trim_fraction * n + 1e-9)  # the slack keeps 0.29·100 = 28.999… at 29
    return _coordinate_wise(arrays_list, lambda stack: np.sort(stack, axis=0)[k:n - k].mean(axis=0))


def _norm(arrays: Arrays) -> float:
    return math.sqrt(sum(float(np.vdot(d, d)) for d in arrays.values()))


def update_norm(global_arrays: Arrays, arrays: Arrays) -> float:
    """‖wₙ − w‖₂ over all weights together: how far one local model moved from the global one."""
    _check_like(global_arrays, arrays, "model")
    return _norm({n: np.asarray(arrays[n], dtype=np.float64) - np.asarray(w, dtype=np.float64)
                  for n, w in global_arrays.items()})


def clip_updates(global_arrays: Arrays, arrays_list: Sequence[Arrays],
                 bound: float) -> tuple[list[Arrays], list[bool]]:
    """Each wₙ replaced by w + (wₙ − w)·min(1, bound/‖wₙ − w‖₂), the norm over all weights together,
    so no single update can move the aggregate further than ``bound``; and which ones were shortened."""
    _check_norm_bound(bound)
    _check_like(global_arrays, global_arrays, "global model")
    start = {n: np.asarray(w, dtype=np.float64) for n, w in global_arrays.items()}
    out, clipped = [], []
    for i, arrays in enumerate(arrays_list):
        _check_like(global_arrays, arrays, f"model {i}")
        delta = {n: np.asarray(arrays[n], dtype=np.float64) - w for n, w in start.items()}
        norm = _norm(delta)
        clipped.append(norm > bound)
        out.append({n: (w + delta[n] * (bound / norm)).astype(np.float32) for n, w in start.items()}
                   if norm > bound else arrays)
    return out, clipped


def server_step(global_arrays: Arrays, target_arrays: Arrays, server_lr: float) -> dict[str, np.ndarray]:
    """w_{r+1} = w_r + η·(target − w_r) (docs/ARCHITECTURE.md, "Learning"); η = 1 returns the target exactly."""
    if not (math.isfinite(server_lr) and server_lr > 0):
        raise ValueError(f"server_lr η must be positive and finite, got {server_lr}")
    _check_like(global_arrays, global_arrays, "global model")
    _check_like(global_arrays, target_arrays, "aggregate")
    if server_lr == 1.0:
        return {n: np.asarray(target_arrays[n], dtype=np.float32).copy() for n in global_arrays}
    out = {}
    for name, w in global_arrays.items():
        w64 = np.asarray(w, dtype=np.float64)
        out[name] = (w64 + server_lr * (np.asarray(target_arrays[name], dtype=np.float64) - w64)).astype(np.float32)
    return out


class Strategy:
    """γₙ of a round's results, and the aggregation that uses them; subclasses define :meth:`raw_weights`
    and robust ones :meth:`target` as well.

    With ``update_norm_bound`` set, every local model is first clipped to that L2 distance of the global
    model (:func:`clip_updates`). A strategy keeps no state between rounds: :meth:`aggregate_fit` returns
    what it computed (a :class:`FitOutcome`), so one strategy object can serve any caller in any order.
    """

    name: str = ""

    def __init__(self, update_norm_bound: float | None = None) -> None:
        _check_norm_bound(update_norm_bound)
        self.update_norm_bound = update_norm_bound

    def raw_weights(self, results: Sequence[FitResult]) -> np.ndarray:
        raise NotImplementedError

    def weights(self, results: Sequence[FitResult]) -> np.ndarray:
        """Normalized γₙ, in the order of ``results``; ValueError on none or a repeated intersection."""
        if not results:
            raise ValueError("no results to weigh")
        names = [r.intersection for r in results]
        if len(set(names)) != len(names):
            raise ValueError(f"more than one result per intersection: {sorted(names)}")
        return normalize(self.raw_weights(results))

    def aggregate_fit(self, global_arrays: Arrays, results: Sequence[FitResult], server_lr: float) -> FitOutcome:
        """The next global model — Eq. 6's server step from ``global_arrays`` towards :meth:`target` of the
        (clipped, when a norm bound is set) local models — with the γₙ, norms and clips that made it."""
        gamma = self.weights(results)
        norms = {r.intersection: update_norm(global_arrays, r.arrays) for r in results}
        local, clipped = [r.arrays for r in results], [False] * len(results)
        if self.update_norm_bound is not None:
            local, clipped = clip_updates(global_arrays, local, self.update_norm_bound)
        return FitOutcome(arrays=server_step(global_arrays, self.target(local, gamma), server_lr),
                          gammas=tuple(float(g) for g in gamma), update_norms=norms,
                          clipped=tuple(r.intersection for r, c in zip(results, clipped) if c))

    def target(self, arrays_list: Sequence[Arrays], gamma: np.ndarray) -> dict[str, np.ndarray]:
        """Where the server step heads: Σₙ γₙ wₙ."""
        return weighted_average(arrays_list, gamma)


class DensityStrategy(Strategy):
    """The paper's density-aware γₙ = Dₙ/ΣD (e.g. 1:3:5:7 for 300/900/1500/2100 veh/lane/h)."""

    name = "density"

    def raw_weights(self, results: Sequence[FitResult]) -> np.ndarray:
        return np.array([r.density for r in results], dtype=np.float64)


class UniformStrategy(Strategy):
    """The paper's same-proportion baseline: γₙ = 1/N."""

    name = "uniform"

    def raw_weights(self, results: Sequence[FitResult]) -> np.ndarray:
        return np.ones(len(results))


class SamplesStrategy(Strategy):
    """FedAvg: γₙ = dₙ/d, by the number of stored experiences."""

    name = "samples"

    def raw_weights(self, results: Sequence[FitResult]) -> np.ndarray:
        return np.array([r.samples for r in results], dtype=np.float64)


class MedianStrategy(UniformStrategy):
    """Coordinate-wise median: moved by a minority of models only within the others' range.

    :meth:`weights` stays the uniform 1/N, for logging only: no γₙ enters the median.
    """

    name = "median"

    def target(self, arrays_list: Sequence[Arrays], gamma: np.ndarray) -> dict[str, np.ndarray]:
        return coordinate_median(arrays_list)


class TrimmedMeanStrategy(UniformStrategy):
    """Coordinate-wise mean without the ⌊β·N⌋ extremes at each end (:func:`trimmed_mean`).

    :meth:`weights` stays the uniform 1/N, for logging only: which models count differs per coordinate.
    """

    name = "trimmed_mean"

    def __init__(self, trim_fraction: float = TRIM_FRACTION, update_norm_bound: float | None = None) -> None:
        _check_trim_fraction(trim_fraction)
        super().__init__(update_norm_bound)
        self.trim_fraction = trim_fraction

    def target(self, arrays_list: Sequence[Arrays], gamma: np.ndarray) -> dict[str, np.ndarray]:
        return trimmed_mean(arrays_list, self.trim_fraction)


STRATEGIES: dict[str, type[Strategy]] = {s.name: s for s in (
    DensityStrategy, UniformStrategy, SamplesStrategy, MedianStrategy, TrimmedMeanStrategy)}


def make_strategy(name: str, *, trim_fraction: float = TRIM_FRACTION,
                  update_norm_bound: float | None = None) -> Strategy:
    """The strategy called ``name`` (``trim_fraction`` used by trimmed_mean only); ValueError naming the
    choices otherwise, or on a trim fraction outside [0, 0.5) or a norm bound that is not positive."""
    try:
        cls = STRATEGIES[name]
    except KeyError:
        raise ValueError(f"unknown strategy {name!r}; choose one of {', '.join(STRATEGIES)}") from None
    if issubclass(cls, TrimmedMeanStrategy):
        return cls(trim_fraction, update_norm_bound)
    return cls(update_norm_bound)
