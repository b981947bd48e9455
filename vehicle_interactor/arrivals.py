"""Poisson arrivals per lane with a headway floor (paper Eq. 2, docs/ARCHITECTURE.md, "World").

Headways are max(Exp(λ), floor) with λ = density/3600 per second: the authors' generator, whose
1 s floor turns 2100 nominal into ≈1840 effective veh/lane/hour. Each intersection draws from its own
generator so that a batch reproduces the same intersections run one by one.
"""

from __future__ import annotations

import numpy as np

from vehicle_interactor.geometry import N_LANES

CHUNK = 256  # headways drawn per lane at a time
NONE_DUE = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0))  # read-only by convention


def effective_rate(density: float, floor: float) -> float:
    """Arrivals per hour once headways are floored: 3600 / E[max(Exp(λ), floor)]."""
    if density <= 0:
        return 0.0
    lam = density / 3600.0
    return 3600.0 / (floor + np.exp(-lam * floor) / lam)


class ArrivalProcess:
    """Next arrival time of every (intersection, lane), advanced event by event, vectorized."""

    def __init__(self, densities: np.ndarray, generators: list[np.random.Generator], floor: float):
        self.scale = np.where(densities > 0, 3600.0 / np.maximum(densities, 1e-12), np.inf)  # 1/λ (s)
        self.floor = floor
        self.generators = generators
        self.headways = np.zeros((len(generators), N_LANES, CHUNK))
        self.cursor = np.zeros((len(generators), N_LANES), dtype=np.int64)
        for b in range(len(generators)):
            self._refill(b)
        self.next_time = self._take(np.arange(len(generators)).repeat(N_LANES), np.tile(np.arange(N_LANES), len(generators))).reshape(-1, N_LANES)
        self.earliest = float(self.next_time.min())  # nothing is due before this

    def _refill(self, b: int) -> None:
        draws = self.generators[b].exponential(1.0, size=(N_LANES, CHUNK)) * self.scale[b]
        self.headways[b] = np.maximum(draws, self.floor)
        self.cursor[b] = 0

    def _take(self, bs: np.ndarray, ls: np.ndarray) -> np.ndarray:
        for b in np.unique(bs[self.cursor[bs, ls] >= CHUNK]):
            self._refill(int(b))
        out = self.headways[bs, ls, self.cursor[bs, ls]]
        self.cursor[bs, ls] += 1
        return out

    def due(self, now: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pop every arrival at or before `now`: (intersection, lane, arrival time), in time order per lane."""
        if now + 1e-9 < self.earliest:
            return NONE_DUE
        out_b, out_l, out_t = [], [], []
        while True:
            bs, ls = np.nonzero(self.next_time <= now + 1e-9)
            if bs.size == 0:
                break
            out_b.append(bs)
            out_l.append(ls)
            out_t.append(self.next_time[bs, ls].copy())
            self.next_time[bs, ls] += self._take(bs, ls)
        self.earliest = float(self.next_time.min())
        if not out_b:
            return NONE_DUE
        return np.concatenate(out_b), np.concatenate(out_l), np.concatenate(out_t)
