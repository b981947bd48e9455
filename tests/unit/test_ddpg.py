"""The DDPG benchmark learner: replay ring, soft update convention, reward, transition joining, a tiny run."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from common.config import load_config
from common.policy import NumpyPolicy, expected_shapes, initial_arrays
from experiments.rl import DDPGParams, ExplorationNoise, ReplayBuffer, agent_transitions, soft_update, train_ddpg, vehicle_keys
from vehicle_interactor.fleet import Fleet
from vehicle_interactor.geometry import FIRST_CROSS
from vehicle_interactor.physics import nearest_distance
from vehicle_interactor.world import World


def rows(n: int, start: int = 0):
    """n distinguishable transitions: every field of row i holds start + i."""
    v = np.arange(start, start + n, dtype=np.float32)
    return np.repeat(v[:, None], 24, axis=1), v, v, np.repeat(v[:, None], 24, axis=1) + 0.5, v % 2


def test_replay_ring_overwrites_oldest_and_samples_shapes():
    buf = ReplayBuffer(5)
    buf.add(*rows(3))
    assert len(buf) == 3 and buf.head == 3
    buf.add(*rows(4, start=3))  # 7 rows into 5 slots: 0 and 1 are overwritten by 5 and 6
    assert len(buf) == 5 and buf.head == 2
    assert sorted(buf.a.tolist()) == [2, 3, 4, 5, 6]
    assert buf.a[:2].tolist() == [5, 6] and buf.s[0, 0] == 5 and buf.s2[1, 3] == 6.5
    s, a, r, s2, done = buf.sample(32, np.random.default_rng(0))
    assert s.shape == (32, 24) and s2.shape == (32, 24) and a.shape == r.shape == done.shape == (32,)
    assert s.dtype == np.float32 and set(a.tolist()) <= {2, 3, 4, 5, 6}
    assert np.array_equal(s[:, 0], a) and np.array_equal(s2[:, 0], a + 0.5)  # rows stay whole


def test_replay_add_more_than_capacity_keeps_newest():
    buf = ReplayBuffer(4)
    buf.add(*rows(10))
    assert len(buf) == 4 and sorted(buf.a.tolist()) == [6, 7, 8, 9]
    with pytest.raises(ValueError):
        ReplayBuffer(3).sample(2, np.random.default_rng(0))


def test_soft_update_keeps_tau_of_the_target():
    target, online = nn.Linear(1, 1), nn.Linear(1, 1)
    with torch.no_grad():
        target.weight.fill_(1.0), target.bias.fill_(0.0)
        online.weight.fill_(3.0), online.bias.fill_(2.0)
    soft_update(target, online, 0.99)  # θ' ← 0.99·θ' + 0.01·θ
    assert target.weight.item() == pytest.approx(1.02) and target.bias.item() == pytest.approx(0.02)
    soft_update(target, online, 0.99)
    assert target.weight.item() == pytest.approx(0.99 * 1.02 + 0.03)
    assert online.weight.item() == 3.0  # the online network is untouched
    soft_update(target, online, 0.0)  # τ = 0 copies
    assert target.bias.item() == pytest.approx(2.0)


def test_ou_noise_follows_each_vehicle_and_keeps_its_std():
    noise = ExplorationNoise("ou", sigma=1.0, theta=1.0, dt=0.1, rng=np.random.default_rng(0))
    a, b = vehicle_keys(np.array([0]), np.array([1])), vehicle_keys(np.array([0, 1]), np.array([2, 1]))
    path = np.array([noise(vehicle_keys(np.zeros(400, int), np.arange(400)))])  # 400 vehicles, one step
    for _ in range(199):
        path = np.vstack([path, noise(vehicle_keys(np.zeros(400, int), np.arange(400)))])
    lag1 = np.corrcoef(path[:-1].ravel(), path[1:].ravel())[0, 1]
    assert lag1 == pytest.approx(0.9, abs=0.02) and path.std() == pytest.approx(1.0, abs=0.05)
    x = noise(a)  # vehicle (0, 1) carries on from its last value; the others are forgotten
    assert abs(x[0] - 0.9 * path[-1, 1]) < 4 * np.sqrt(1 - 0.81)
    y = noise(b)  # (0, 2) was forgotten, (1, 1) is new: both start afresh, independent of the old path
    assert y.shape == (2,) and noise.keys.tolist() == b.tolist()
    iid = ExplorationNoise("gaussian", sigma=0.5, theta=1.0, dt=0.1, rng=np.random.default_rng(1))
    g = np.array([iid(vehicle_keys(np.zeros(400, int), np.arange(400))) for _ in range(100)])
    assert abs(np.corrcoef(g[:-1].ravel(), g[1:].ravel())[0, 1]) < 0.03 and g.std() == pytest.approx(0.5, abs=0.02)


def test_nearest_distance_in_the_plane():
    f = Fleet.empty(2, 3)
    k = int(FIRST_CROSS[0])  # lane 0 meets lane k where lane 0 is at +offset and lane k at −offset
    f.active[0, 0, :2] = True
    f.position[0, 0, :2] = (8.0, 30.0)  # same lane: 22 m apart
    f.active[0, k, 0], f.position[0, k, 0] = True, -1.0  # 3 m and 4 m short of that conflict point: 5 m apart
    f.active[1, 0, 0], f.position[1, 0, 0] = True, 8.0  # alone at its intersection
    f.position[1, 0, 1] = 8.5  # inactive: not a neighbour
    d = nearest_distance(f, load_config().world)
    assert d[0, 0, 0] == pytest.approx(5.0) and d[0, k, 0] == pytest.approx(5.0) and d[0, 0, 1] == pytest.approx(22.0)
    assert np.isinf(d[1, 0, 0]) and np.isinf(d[1, 0, 1]) and np.isinf(d[0, 1]).all()


def test_nearest_distance_agrees_with_the_world_collisions():
    """The rule never comes within the collision distance; random driving's new collisions are that close."""
    cfg = load_config()
    c = cfg.world.collision_distance
    rule = World(cfg, [2100.0], seed=2)
    closest = np.inf
    for _ in range(600):
        rule.step("rule")
        closest = min(closest, nearest_distance(rule.fleet, cfg.world).min())
    assert rule.metrics()[0]["collided"] == 0 and c < closest < 10
    rng = np.random.default_rng(0)
    world, new, close = World(cfg, [2100.0], seed=4), 0, 0
    before = world.fleet.collided.copy()
    for _ in range(600):
        world.step("model", model=lambda s: rng.uniform(-3, 3, len(s)))
        f = world.fleet
        before = before if before.shape == f.collided.shape else np.zeros_like(f.collided)
        hit = f.collided & ~before & f.active
        new += int(hit.sum())
        close += int((hit & (nearest_distance(f, cfg.world) < c)).sum())
        before = f.collided.copy()
    assert new > 20 and close >= 0.9 * new


def test_agent_transitions_take_the_next_observation_and_done_from_the_step():
    states = np.arange(2 * 24, dtype=np.float32).reshape(2, 24)
    actions = np.array([0.5, -1.0], np.float32)
    obs = {"vehicle_3": np.full(24, 7.0, np.float32), "vehicle_9": states[1], "vehicle_12": np.zeros(24, np.float32)}
    s, a, r, s2, done = agent_transitions(["vehicle_3", "vehicle_9"], states, actions, obs,
                                          {"vehicle_3": -0.25, "vehicle_9": -50.0, "vehicle_12": 0.0},
                                          {"vehicle_3": False, "vehicle_9": True, "vehicle_12": False})
    assert s is states and a is actions and r.tolist() == [-0.25, -50.0] and done.tolist() == [0.0, 1.0]
    assert np.array_equal(s2[0], obs["vehicle_3"]) and np.array_equal(s2[1], states[1]) and s2.shape == (2, 24)  # newcomer left out
    assert s2.dtype == r.dtype == done.dtype == np.float32


def test_tiny_training_run_learns_weights_of_the_policy_shape():
    pytest.importorskip("pettingzoo", reason="DDPG drives the PettingZoo environment: pip install -e '.[rl]'")
    cfg = load_config(overrides={"vehicle.episode_seconds": 4.0})
    params = DDPGParams(warmup_transitions=30, batch_size=16, updates_per_step=2)
    seen = []
    result = train_ddpg(cfg, 1800.0, 2, seed=3, progress=lambda e, n: seen.append((e, n)), params=params)
    shapes = expected_shapes(cfg.learning.hidden)
    assert {k: v.shape for k, v in result.weights.items()} == shapes
    assert all(v.dtype == np.float32 and np.isfinite(v).all() for v in result.weights.values())
    start = initial_arrays(3, cfg.learning.hidden)
    assert any(not np.array_equal(result.weights[k], start[k]) for k in shapes)
    assert seen == [(1, 2), (2, 2)] and [r["episode"] for r in result.curve] == [0, 1]
    for row in result.curve:
        for key in ("return", "collisions", "mean_velocity", "discomfort_per_step", "actor_loss", "critic_loss", "wall_s"):
            assert key in row
        assert row["detected_collisions"] == row["collisions"]
        assert row["transitions"] > 0 and np.isfinite(row["return"]) and row["return"] <= 0
    # the second episode's buffer is past warm-up from its start: 2 updates per environment step, of which there are
    # 40 world steps less those before the first vehicle enters (it arrives no earlier than the 1 s headway floor)
    second = result.curve[1]
    assert 0 < second["steps"] <= 30 and second["updates"] == 2 * second["steps"] and np.isfinite(second["critic_loss"])
    assert result.config["gamma"] == 0.8 and result.config["tau"] == 0.99 and result.config["batch_size"] == 16
    assert result.config["reward"]["w_gap"] == 2.0 and result.config["reward"]["collision_penalty"] == 50.0
    actions = NumpyPolicy(result.weights, hidden=cfg.learning.hidden)(np.zeros((2, 24), np.float32))
    assert actions.shape == (2,) and np.all(np.abs(actions) <= 3)
    with pytest.raises(ValueError):
        train_ddpg(cfg, 1800.0, 0, seed=3)
