"""World.observe / World.advance: the two halves of a step that outside controllers (the RL environments) use."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import load_config
from vehicle_interactor.fleet import Fleet
from vehicle_interactor.world import ENGINES, World

CFG = load_config()


def fleet_fields(world: World) -> dict[str, np.ndarray]:
    from dataclasses import fields

    return {f.name: getattr(world.fleet, f.name).copy() for f in fields(Fleet)}


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("variant", ["default", "paper"])
def test_observe_then_advance_with_the_rule_is_step_rule(engine, variant):
    cfg = load_config(overrides={"rule.variant": variant})
    stepped, controlled = World(cfg, [1800.0], seed=3, engine=engine), World(cfg, [1800.0], seed=3, engine=engine)
    for _ in range(400):
        stepped.step("rule")
        seen = controlled.observe(want_state=False)
        assert seen.state is None
        controlled.advance(seen.rule_action)
    assert controlled.metrics() == stepped.metrics() and controlled.metrics()[0]["vehicles"] > 30
    a, b = fleet_fields(stepped), fleet_fields(controlled)
    assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


@pytest.mark.parametrize("engine", ENGINES)
def test_advance_with_a_model_is_step_model_and_the_experience_is_the_observation(engine):
    def model(states):
        return np.sin(states[:, 0] / 10.0) * 2.5  # any deterministic function of the state

    stepped, controlled = World(CFG, [2100.0], seed=9, engine=engine), World(CFG, [2100.0], seed=9, engine=engine)
    compared = 0
    for _ in range(300):
        exp = stepped.step("model", model=model, want_experience=True)
        seen = controlled.observe()
        controlled.advance(model(seen.state))
        if exp is None:
            assert seen.vehicle_id.size == 0
            continue
        assert np.array_equal(exp.state, seen.state) and np.array_equal(exp.vehicle_id, seen.vehicle_id)
        assert np.array_equal(exp.rule_action, seen.rule_action) and np.array_equal(exp.model_action, model(seen.state))
        compared += seen.vehicle_id.size
    assert compared > 1000 and controlled.metrics() == stepped.metrics()


def test_both_engines_give_the_same_outcomes_under_outside_actions():
    worlds = [World(CFG, [2100.0, 900.0], seed=4, engine=e) for e in ENGINES]
    rng = np.random.default_rng(1)
    for _ in range(300):
        seen = [w.observe() for w in worlds]
        action = rng.uniform(-4, 4, seen[0].vehicle_id.size)  # beyond the bounds too: the world clips
        outs = [w.advance(action) for w in worlds]
        assert np.array_equal(seen[0].state, seen[1].state)
        for name in ("position", "velocity", "acceleration", "command", "jerk", "collided", "new_collision", "exited"):
            assert np.array_equal(getattr(outs[0], name), getattr(outs[1], name)), name
    assert worlds[0].metrics() == worlds[1].metrics() and worlds[0].metrics()[0]["collided"] > 0


@pytest.mark.parametrize("engine", ENGINES)
def test_the_outcome_is_what_the_next_observation_and_the_tally_show(engine):
    """Velocity, acceleration and command after a step are the next state's ego features; exited rows are
    gone from the next observation; first collisions add up to the world's collision count."""
    world = World(CFG, [2100.0], seed=5, engine=engine)
    rng = np.random.default_rng(0)
    checked = exits = new_collisions = 0
    seen = world.observe()
    for _ in range(500):
        action = rng.uniform(-3, 3, seen.vehicle_id.size)
        out = world.advance(action)
        assert np.array_equal(out.command, np.clip(action, -3, 3))
        assert np.allclose(out.jerk, (out.acceleration - seen.state[:, 2]) / CFG.world.dt, atol=1e-3)
        nxt = world.observe()
        row = {int(v): i for i, v in enumerate(nxt.vehicle_id)}
        for i, v in enumerate(seen.vehicle_id.tolist()):
            assert out.exited[i] == (v not in row) == (out.position[i] < CFG.world.exit_position)
            if v in row:
                ego = nxt.state[row[v], :4]
                assert np.allclose(ego, [out.position[i], out.velocity[i], out.acceleration[i], out.command[i]], atol=1e-4)
                checked += 1
        exits += int(out.exited.sum())
        new_collisions += int(out.new_collision.sum())
        assert not (out.new_collision & ~out.collided).any()
        seen = nxt
    world.advance(rng.uniform(-3, 3, seen.vehicle_id.size))
    assert checked > 3000 and exits > 20 and new_collisions == world.metrics()[0]["collided"] > 0


def test_observe_and_advance_alternate_and_take_one_action_per_row():
    world = World(CFG, [1500.0], seed=0)
    with pytest.raises(RuntimeError):
        world.advance(np.zeros(0))
    seen = world.observe()
    with pytest.raises(RuntimeError):
        world.observe()
    with pytest.raises(RuntimeError):
        world.step()
    with pytest.raises(ValueError):
        world.advance(np.zeros(seen.vehicle_id.size + 1))
    world.advance(np.zeros(seen.vehicle_id.size))
    assert world.step_index == 1
    world.step()  # step is observe + advance: it leaves nothing pending
    world.observe()
