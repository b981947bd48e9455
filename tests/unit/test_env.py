"""The PettingZoo and Gymnasium environments over the world (vehicle_interactor.env, vehicle_interactor.gym_env)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("pettingzoo", reason="the PettingZoo environment needs the rl extra: pip install -e '.[rl]'")
gymnasium = pytest.importorskip("gymnasium", reason="the Gymnasium environment needs the rl extra: pip install -e '.[rl]'")

from gymnasium.utils.env_checker import check_env  # noqa: E402
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test  # noqa: E402

from common.config import RewardParams, load_config  # noqa: E402
from common.policy import NumpyPolicy, initial_arrays  # noqa: E402
from vehicle_interactor.env import (AGENT_COLOUR, GYM_ID, IntersectionParallelEnv, draw_intersection, env,  # noqa: E402
                                    parallel_env, state_bounds, step_reward)
from vehicle_interactor.geometry import lane_xy  # noqa: E402
from vehicle_interactor.gym_env import IntersectionEnv  # noqa: E402
from vehicle_interactor.world import World  # noqa: E402

CFG = load_config()
W = CFG.world
# An upper bound on the names, not the names an episode will use: PettingZoo warns when they differ.
BOUND_WARNING = "No agents present but not all possible_agents are terminated or truncated"


def random_policy(seed: int):
    rng = np.random.default_rng(seed)
    return lambda agents: {a: rng.uniform(W.a_min, W.a_max, 1).astype(np.float32) for a in agents}


def run_episode(e, seed: int, policy) -> list[tuple]:
    """Every step's (obs, rewards, terminated, truncated, infos) of one episode under `policy`."""
    obs, infos = e.reset(seed=seed)
    steps = [(obs, {}, {}, {}, infos)]
    while e.agents:
        steps.append(e.step(policy(e.agents)))
    return steps


def assert_no_warnings_but_the_bound(record) -> None:
    others = {str(w.message) for w in record} - {BOUND_WARNING}
    assert not others, others


# ----------------------------------------------------------------------------- PettingZoo
@pytest.mark.parametrize("overrides,density", [({}, 1200.0), ({"state.features": "paper"}, 2100.0),
                                                ({"rule.variant": "paper"}, 300.0)])
def test_parallel_api_and_seed_tests_pass(overrides, density):
    cfg = load_config(overrides=overrides)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        parallel_api_test(parallel_env(config=cfg, density=density), num_cycles=1000)
        parallel_seed_test(lambda: parallel_env(config=cfg, density=density), num_cycles=300)
    assert_no_warnings_but_the_bound(record)


def test_aec_api_test_passes():
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        api_test(env(density=1500.0), num_cycles=300)
    assert_no_warnings_but_the_bound(record)


def test_a_seed_gives_the_same_episode_and_another_seed_another():
    def flat(steps):
        return [(sorted(o), [o[k].tobytes() for k in sorted(o)], sorted(r.items())) for o, r, *_ in steps]

    a = run_episode(parallel_env(density=1800.0, episode_seconds=20.0), 7, random_policy(0))
    b = run_episode(parallel_env(density=1800.0, episode_seconds=20.0), 7, random_policy(0))
    c = run_episode(parallel_env(density=1800.0, episode_seconds=20.0), 8, random_policy(0))
    assert flat(a) == flat(b) and flat(a) != flat(c)
    e = parallel_env(density=1800.0, episode_seconds=5.0)  # seed-less resets continue from the last seed
    first, again = [list(run_episode(e, s, random_policy(1))[0][0]) for s in (3, 3)]
    assert first == again
    e.reset(seed=3)
    unseeded = [sorted(e.reset()[0]) for _ in range(2)]
    e.reset(seed=3)
    assert unseeded == [sorted(e.reset()[0]) for _ in range(2)]


def test_rule_actions_from_the_infos_drive_the_world_as_the_rule_does():
    """Every agent driven by its info's rule_action reproduces World.run under the rule, bit for bit."""
    e = parallel_env(density=2100.0, episode_seconds=30.0)
    obs, infos = e.reset(seed=11)
    while e.agents:
        obs, _, _, _, infos = e.step({a: np.array([infos[a]["rule_action"]]) for a in e.agents})
    want = World(CFG, [2100.0], seed=11).run(30.0)[0]
    got = e.world.metrics()[0]  # its last observation admitted the vehicles of t = 30 s too: `vehicles` differs
    assert got["completed"] > 25 and got["collided"] == 0
    for key in ("completed", "collided", "mean_velocity", "discomfort_sum", "discomfort_per_step"):
        assert got[key] == want[key], key


def test_agents_appear_on_entry_and_leave_on_exit_or_collision_for_good():
    e = parallel_env(density=2100.0, episode_seconds=40.0)
    obs, infos = e.reset(seed=2)
    policy, first_seen, gone = random_policy(5), {}, set()
    exited = collided = cut = 0
    for name, o in obs.items():
        first_seen[name] = o
    while e.agents:
        acting = list(e.agents)
        obs, rewards, terminated, truncated, infos = e.step(policy(acting))
        for name in acting:
            cut += truncated[name]
            if terminated[name]:
                gone.add(name)
                exited += infos[name]["exited"]
                collided += infos[name]["collided"]
                assert infos[name]["exited"] or infos[name]["collided"]
                if infos[name]["collided"]:
                    assert rewards[name] <= -CFG.reward.collision_penalty  # the penalty, and ≤ 0 costs
                    assert int(name.split("_")[1]) in {int(v) for v in e.world.fleet.vehicle_id[e.world.fleet.collided]}
        for name in e.agents:
            assert name not in gone
            if name not in first_seen:
                first_seen[name] = obs[name]
                assert obs[name][0] == W.lane_length  # it has just entered
                assert rewards[name] == 0.0 and not terminated[name]
    assert exited >= 5 and collided >= 20  # random driving collides a lot
    assert exited + collided + cut == len(first_seen)  # every agent ended once: exit, collision or the time limit
    assert all(o[0] == W.lane_length for o in first_seen.values())
    assert set(first_seen) <= set(e.possible_agents)


def test_truncation_ends_every_remaining_agent_at_the_episode_length():
    e = parallel_env(density=1200.0, episode_seconds=12.0, warmup_seconds=3.0)
    e.reset(seed=4)
    steps = 0
    while e.agents:
        acting = list(e.agents)
        obs, rewards, terminated, truncated, infos = e.step(random_policy(steps)(acting))
        steps += 1
    assert e.world.step_index == 150  # 3 s of warm-up + 12 s
    assert any(truncated.values()) and all(truncated[a] != terminated[a] for a in acting)
    assert all(np.isfinite(o).all() for o in obs.values())
    with pytest.raises(RuntimeError):
        e.step({})


def test_rewards_are_the_documented_function_of_the_next_observation():
    weights = RewardParams(w_gap=0.0)
    cfg = load_config(overrides={"reward.w_gap": 0.0})
    e = parallel_env(config=cfg, density=1500.0, episode_seconds=20.0)
    obs, _ = e.reset(seed=6)
    policy, checked = random_policy(2), 0
    while e.agents:
        before, acting = obs, list(e.agents)
        obs, rewards, terminated, _, infos = e.step(policy(acting))
        for name in acting:
            if not infos[name]["exited"]:
                v, jerk = obs[name][1], (obs[name][2] - before[name][2]) / W.dt
                want = step_reward(np.array([v]), np.array([jerk]), np.array([np.inf]),
                                   np.array([infos[name]["collided"]]), weights, W)[0]
                assert rewards[name] == pytest.approx(want, abs=1e-3)
                checked += 1
    assert checked > 500


def test_reward_collision_below_every_collision_free_step_and_speed_pays():
    p = RewardParams(w_gap=2.0)
    one = lambda x: np.array([x])  # noqa: E731
    worst_free = step_reward(one(W.v_min), one((W.a_max - W.a_min) / W.dt), one(0.0), one(False), p, W)
    best_collision = step_reward(one(W.v_max), one(0.0), one(np.inf), one(True), p, W)
    assert best_collision[0] < worst_free[0]
    assert best_collision[0] == pytest.approx(-p.collision_penalty)  # at v_max, no jerk, alone: only the penalty
    assert step_reward(one(W.v_max), one(0.0), one(np.inf), one(False), p, W)[0] == 0.0  # the best step
    v, free = np.array([6.0, 9.0, 13.0]), np.zeros(3, bool)
    same_comfort = step_reward(v, np.full(3, 3.0), np.full(3, 30.0), free, p, W)
    assert same_comfort[0] < same_comfort[1] < same_comfort[2]
    smooth, jerky = step_reward(np.full(2, 10.0), np.array([1.0, 20.0]), np.full(2, 50.0), free[:2], p, W)
    assert jerky < smooth
    near, nearer = step_reward(np.full(2, 10.0), np.zeros(2), np.array([4.0, 1.0]), free[:2], p, W)
    far = step_reward(one(10.0), one(0.0), one(p.gap_safe), one(False), p, W)[0]
    assert nearer < near < far == pytest.approx(10 / 13 - 1)  # proximity costs only inside gap_safe
    # the exact formula: w_v (v/v_max − 1) − w_j (j/j_ref)² − w_g (1 − d/d_safe)²
    assert nearer == pytest.approx(p.w_velocity * (10 / 13 - 1) - p.w_gap * (1 - 1.0 / p.gap_safe) ** 2)
    assert jerky == pytest.approx(p.w_velocity * (10 / 13 - 1) - p.w_jerk * (20.0 / p.jerk_ref) ** 2)
    assert RewardParams().w_gap == 0.0  # the default is the paper's three indicators


@pytest.mark.parametrize("features", ["reservation", "paper"])
def test_every_observation_lies_in_the_state_bounds(features):
    cfg = load_config(overrides={"state.features": features})
    low, high = state_bounds(cfg)
    e = parallel_env(config=cfg, density=2100.0, episode_seconds=40.0)
    space = e.observation_space("vehicle_0")
    assert np.array_equal(space.low, low) and np.array_equal(space.high, high)
    seen = np.concatenate([np.stack(list(o.values())) for o, *_ in run_episode(e, 1, random_policy(3)) if o])
    assert seen.shape[0] > 2000 and ((seen >= low) & (seen <= high)).all()
    tight = (seen.min(axis=0) == low) | (seen.max(axis=0) == high)
    assert tight[:2].all()  # the ego's bounds are reached: the entry position, a velocity limit


def test_render_draws_each_agent_where_it_is():
    e = parallel_env(density=1500.0, render_mode="rgb_array", warmup_seconds=20.0)
    e.reset(seed=3)
    img = e.render()
    assert img.shape == (400, 400, 3) and img.dtype == np.uint8
    f = e.world.fleet
    b, lane, slot = np.nonzero(f.active)
    x, y = lane_xy(lane, f.position[b, lane, slot], W.conflict_offset)
    extent = W.lane_length + 2 * W.conflict_offset
    cols, rows = ((x + extent) * 400 / (2 * extent)).astype(int), ((extent - y) * 400 / (2 * extent)).astype(int)
    assert len(e.agents) > 5 and all((img[r, c] == AGENT_COLOUR).all() for r, c in zip(rows, cols))
    empty = draw_intersection(W, np.zeros(0, int), np.zeros(0), np.zeros((0, 3), np.uint8))
    assert (img != empty).any(axis=2).sum() > 20 * len(e.agents)  # each vehicle is a visible square
    assert not (empty == AGENT_COLOUR).all(axis=2).any()
    with pytest.warns(UserWarning, match="render_mode"):
        assert parallel_env().render() is None  # no render_mode: a warning, no image


def test_step_refuses_missing_or_unknown_agents():
    e = parallel_env(density=1500.0, warmup_seconds=10.0)
    e.reset(seed=0)
    actions = random_policy(0)(e.agents)
    with pytest.raises(ValueError):
        e.step(dict(list(actions.items())[1:]))
    with pytest.raises(ValueError):
        e.step({**actions, "vehicle_999999": np.zeros(1, np.float32)})
    with pytest.raises(ValueError):
        IntersectionParallelEnv(density=0.0)
    with pytest.raises(ValueError):
        IntersectionParallelEnv(config=load_config(overrides={"world.headway_floor": 0.0})).possible_agents


# ----------------------------------------------------------------------------- Gymnasium
def test_gym_env_is_registered_and_passes_check_env():
    made = gymnasium.make(GYM_ID)
    assert isinstance(made.unwrapped, IntersectionEnv)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        check_env(made.unwrapped)
        policy = NumpyPolicy(initial_arrays(0))
        mixed = gymnasium.make(GYM_ID, density=2100.0, others="model+rule", others_model=policy, render_mode="rgb_array")
        check_env(mixed.unwrapped, skip_render_check=False)
    # the one warning: gymnasium recommends a [-1, 1] action Box; ours is the physical acceleration range
    assert all("symmetric and normalized space" in str(w.message) for w in record), [str(w.message) for w in record]


def test_the_ego_is_one_vehicle_from_entry_to_exit_and_the_rule_brings_it_through():
    e = gymnasium.make(GYM_ID, density=2100.0)
    obs, info = e.reset(seed=5)
    ego, steps, total = info["vehicle_id"], 0, 0.0
    assert obs[0] == W.lane_length and info["time"] >= 20.0  # it has just entered, after the warm-up
    while True:
        obs, reward, terminated, truncated, info = e.step(np.array([info["rule_action"]], np.float32))
        steps, total = steps + 1, total + reward
        assert info["vehicle_id"] == ego
        if terminated or truncated:
            break
    trip = (W.lane_length + W.conflict_offset)
    assert terminated and info["exited"] and not info["collided"]
    assert trip / W.v_max / W.dt <= steps <= trip / W.v_min / W.dt + 1 and total < 0
    with pytest.raises(RuntimeError):
        e.unwrapped.step(np.zeros(1, np.float32))


def test_gym_seeds_and_the_others_driver_change_the_episode():
    def episode(seed, **kwargs):
        e = IntersectionEnv(density=1800.0, **kwargs)
        obs, info = e.reset(seed=seed)
        out = [obs.tobytes()]
        while True:
            obs, reward, terminated, truncated, info = e.step(np.array([W.a_max], np.float32))  # full throttle
            out.append((obs.tobytes(), reward))
            if terminated or truncated:
                return out, info

    a, b, c = episode(1), episode(1), episode(2)
    assert a == b and a != c
    policy = NumpyPolicy(initial_arrays(3))
    d = episode(1, others="model", others_model=policy)
    assert d != a
    with pytest.raises(ValueError):
        IntersectionEnv(others="model")
