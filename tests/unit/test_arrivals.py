import numpy as np
import pytest

from common.config import load_config
from vehicle_interactor.arrivals import ArrivalProcess, effective_rate
from vehicle_interactor.world import World


def count_arrivals(density, floor, hours, seeds=4):
    gens = [np.random.default_rng(s) for s in range(seeds)]
    proc = ArrivalProcess(np.full(seeds, density), gens, floor)
    bs, ls, ts = proc.due(hours * 3600.0)
    return bs.size / (seeds * 4 * hours), ts, bs, ls


@pytest.mark.parametrize("density", [300.0, 2100.0])
def test_poisson_rate_without_floor(density):
    rate, *_ = count_arrivals(density, 0.0, hours=5)
    n = density * 5 * 16  # arrivals expected over all lanes and seeds
    assert abs(rate - density) < 4 * np.sqrt(n) / (5 * 16)  # within 4 sigma of a Poisson count


@pytest.mark.parametrize("density", [900.0, 2100.0])
def test_headway_floor_gives_the_effective_rate(density):
    rate, ts, bs, ls = count_arrivals(density, 1.0, hours=5)
    expected = effective_rate(density, 1.0)
    assert abs(rate - expected) / expected < 0.02
    assert abs(effective_rate(2100, 1.0) - 1840) < 1  # docs/ARCHITECTURE.md, "World": 2100 nominal ≈ 1840 effective
    for b in range(4):  # no two arrivals on one lane closer than the floor
        for lane in range(4):
            t = np.sort(ts[(bs == b) & (ls == lane)])
            assert np.diff(t).min() >= 1.0 - 1e-9


def test_exponential_headways_have_unit_coefficient_of_variation():
    _, ts, bs, ls = count_arrivals(600.0, 0.0, hours=5, seeds=1)
    gaps = np.diff(np.sort(ts[ls == 0]))
    assert abs(gaps.std() / gaps.mean() - 1) < 0.1


def test_nothing_is_dropped_arrivals_wait_in_the_queue():
    cfg = load_config(overrides={"world.headway_floor": 0.0, "world.entry_gap": 40.0})
    world = World(cfg, [3000.0], seed=3)
    world.run(120)
    m = world.metrics()[0]
    arrived = int(world.next_id[0])
    assert m["waiting"] > 0
    assert arrived == m["vehicles"] + m["waiting"]
