"""Weighting strategies of the cloud aggregator, Flower-style classes over pure functions.

A round's new global model is Eq. 6 read as a server step (DESIGN.md §4):

    w_{r+1} = w_r + η·(Σₙ γₙ wₙ − w_r),   Σₙ γₙ = 1,

and the strategies differ only in γₙ: ``density`` is the paper's density-aware γₙ = Dₙ/ΣD (Section
III-A, Eq. 6), ``uniform`` the paper's same-proportion baseline, ``samples`` FedAvg's dₙ/d (Eqs. 4–5).
Eq. 6 as printed multiplies γₙ by dₙ/d as well; DESIGN.md §4 takes γₙ alone, so density weighting is
not confounded with store sizes. η = 1 is plain weighted averaging; the authors' code uses η = 0.9.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

Arrays = Mapping[str, np.ndarray]


@dataclass(frozen=True)
class FitResult:
    """One edge trainer's local model for a round, with what the strategies weigh it by."""

    intersection: str
    arrays: dict[str, np.ndarray]
    density: float  # Dₙ, vehicles per lane per hour
    samples: int  # dₙ, experiences in its store
    train_loss: float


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
    if len(arrays_list) == 0:
        raise ValueError("cannot average an empty list of models")
    if len(weights) != len(arrays_list):
        raise ValueError(f"{len(weights)} weights for {len(arrays_list)} models")
    gamma = normalize(weights)
    reference = arrays_list[0]
    for i, arrays in enumerate(arrays_list):
        _check_like(reference, arrays, f"model {i}")
    return {name: sum(g * np.asarray(a[name], dtype=np.float64) for g, a in zip(gamma, arrays_list)).astype(np.float32)
            for name in reference}


def server_step(global_arrays: Arrays, target_arrays: Arrays, server_lr: float) -> dict[str, np.ndarray]:
    """w_{r+1} = w_r + η·(target − w_r) (DESIGN.md §4); η = 1 returns the target exactly."""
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
    """γₙ of a round's results, and the aggregation that uses them; subclasses define :meth:`raw_weights`."""

    name: str = ""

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

    def aggregate_fit(self, global_arrays: Arrays, results: Sequence[FitResult],
                      server_lr: float) -> dict[str, np.ndarray]:
        """The next global model: a server step from ``global_arrays`` towards Σₙ γₙ wₙ."""
        target = weighted_average([r.arrays for r in results], self.weights(results))
        return server_step(global_arrays, target, server_lr)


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


STRATEGIES: dict[str, type[Strategy]] = {s.name: s for s in (DensityStrategy, UniformStrategy, SamplesStrategy)}


def make_strategy(name: str) -> Strategy:
    """The strategy called ``name``; ValueError naming the choices otherwise."""
    try:
        return STRATEGIES[name]()
    except KeyError:
        raise ValueError(f"unknown strategy {name!r}; choose one of {', '.join(STRATEGIES)}") from None
