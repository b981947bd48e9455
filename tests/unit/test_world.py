import numpy as np
import pytest

from common.config import load_config
from vehicle_interactor.arrivals import effective_rate
from vehicle_interactor.trajectory import metrics_from_trajectory, write_trajectory
from vehicle_interactor.world import World

DENSITIES = [300.0, 600.0, 900.0, 1200.0, 1500.0, 1800.0, 2100.0]


def test_same_seed_same_run_and_other_seed_other_run():
    cfg = load_config()
    a = World(cfg, [1500.0], seed=7).run(60)
    b = World(cfg, [1500.0], seed=7).run(60)
    c = World(cfg, [1500.0], seed=8).run(60)
    assert a == b and a != c


@pytest.mark.parametrize("variant", ["default", "paper"])
def test_a_batch_reproduces_the_same_intersections_run_one_by_one(variant):
    cfg = load_config(overrides={"rule.variant": variant})
    batch = World(cfg, [600.0, 2100.0, 1500.0], seed=[4, 5, 6]).run(60)
    singles = [World(cfg, [d], seed=[s]).run(60)[0] for d, s in ((600.0, 4), (2100.0, 5), (1500.0, 6))]
    for got, want in zip(batch, singles):
        assert got.keys() == want.keys()
        for key in got:
            assert np.isclose(got[key], want[key]), key


@pytest.mark.parametrize("variant,density", [("default", 1500.0), ("paper", 2100.0)])
def test_trajectory_csv_recomputes_the_reported_metrics(tmp_path, variant, density):
    cfg = load_config(overrides={"rule.variant": variant})
    world = World(cfg, [density], seed=2, record_trajectory=True)
    reported = world.run(60)[0]
    path = tmp_path / "traj.csv"
    rows = write_trajectory(path, world.trajectory, world.vehicle_records())
    assert rows == world.vehicle_steps
    assert path.read_text().splitlines()[0] == "time,vehicle_id,lane,position,x,y,speed,acceleration"
    recomputed = metrics_from_trajectory(path, cfg.world)
    if variant == "paper":
        assert reported["collided"] > 0  # so that the collision recomputation is exercised
    for key, value in recomputed.items():
        assert np.isclose(value, reported[key], rtol=1e-4), key


def test_experience_carries_state_and_rule_action_of_every_controlled_vehicle():
    world = World(load_config(), [2100.0, 300.0], seed=1)
    for _ in range(200):
        exp = world.step(want_experience=True)
    assert exp.state.shape == (world.fleet.active.sum(), 24)
    assert exp.rule_action.shape == exp.vehicle_id.shape == exp.intersection.shape
    assert set(np.unique(exp.intersection)) <= {0, 1}
    assert np.isfinite(exp.state).all() and (np.abs(exp.rule_action) <= 3).all()


def test_model_modes_use_the_model():
    cfg = load_config()
    brake = lambda s: np.full(len(s), -3.0)  # noqa: E731
    slow = World(cfg, [900.0], seed=1).run(60, mode="model", model=brake)[0]
    mixed = World(cfg, [900.0], seed=1).run(60, mode="model+rule", model=brake)[0]
    rule = World(cfg, [900.0], seed=1).run(60)[0]
    assert slow["mean_velocity"] < mixed["mean_velocity"] < rule["mean_velocity"]
    with pytest.raises(ValueError, match="needs a model"):
        World(cfg, [900.0]).step(mode="model")
    with pytest.raises(ValueError, match="unknown driving mode"):
        World(cfg, [900.0]).step(mode="autopilot")


def test_bad_densities_are_rejected():
    for bad in ([-1.0], [float("nan")], []):
        with pytest.raises(ValueError, match="densities"):
            World(load_config(), bad)


def test_default_rule_keeps_the_papers_promise():
    """0 collisions at every density 300…2100 over 20 seeds × 300 s, mean velocity ≥ 12 m/s."""
    cfg = load_config()
    seeds = list(range(1, 21))
    for density in DENSITIES:
        metrics = World(cfg, [density] * len(seeds), seed=seeds).run(300)
        collided = sum(m["collided"] for m in metrics)
        velocity = np.mean([m["mean_velocity"] for m in metrics])
        assert collided == 0, f"{collided} collided vehicles at {density}"
        assert velocity >= 12.0, f"mean velocity {velocity:.2f} at {density}"
        expected = effective_rate(density, cfg.world.headway_floor) * 4 * 300 / 3600 * len(seeds)
        assert abs(sum(m["vehicles"] for m in metrics) - expected) < 0.05 * expected  # no vehicle held back
        assert sum(m["waiting"] for m in metrics) < 0.01 * expected
