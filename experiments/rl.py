"""The paper's benchmark RL learner (Section V-C, Fig. RL_perf): DDPG in one process, beside the federated IL.

    python -m experiments.rl --density 1200 --episodes 10 --seed 0 [--out runs/rl.json]

Every vehicle of one intersection at one training density is an agent of the PettingZoo environment
`vehicle_interactor.IntersectionParallelEnv` (the interface a user's RL library drives) and is driven by the actor plus
exploration noise (Gaussian, or Ornstein-Uhlenbeck per vehicle); each agent's step is a transition
(s, a, r, s', done) for a bounded replay buffer, and the actor and a critic Q(s, a) are trained with
DDPG (target networks, soft update). The reward is the environment's (`config.reward`'s terms) with
DDPG's weights, `DDPGParams.reward`. The actor *is* the project's
policy (`edge_trainer.make_policy`), so its weights drive `common.policy.NumpyPolicy` and
`vehicle_interactor.evaluate` like any imitation-learned model. Reward, τ convention and hyper-parameters:
docs/DESIGN-CHOICES.md, "RL benchmark (DDPG)". Each episode is a fresh `World` with its own seed
(never one of the evaluation's held-out seeds).
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import time
from collections.abc import Callable
from typing import Literal
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from common.config import DUCFConfig, RewardParams, load_config
from common.state_layout import ACTION_SCALE, FEATURE_SCALE, STATE_DIM
from edge_trainer import make_policy, policy_arrays

log = logging.getLogger("ducf.experiments.rl")
DEFAULT_EPISODES = 10  # 6000 gradient steps (the paper's convergence), ≈ 30 s of CPU per density (docs/DESIGN-CHOICES.md)
QUICK_EPISODES = 2  # a few seconds: smoke runs and quick experiment sizes
TRAIN_SEED_BASE = 1_000_000  # episode e of run seed s uses world seed base + 1000·s + e: never an evaluation seed
EVAL_DENSITIES = tuple(float(d) for d in range(300, 2101, 300))
_KEY_STRIDE = np.int64(1 << 40)  # key = intersection · stride + vehicle id (ids are per intersection)


class DDPGParams(BaseModel):
    """DDPG hyper-parameters; γ, τ and the batch size are the paper's (Table "Parameters for Neural Networks")."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    gamma: float = Field(0.8, ge=0, lt=1, description="discount per 0.1 s step (paper)")
    tau: float = Field(0.99, ge=0, le=1,
                       description="soft update θ' ← τ·θ' + (1−τ)·θ: the share the target keeps (paper's 0.99)")
    lr_actor: float = Field(1e-4, gt=0, description="Adam, decays linearly to 0 over the run (paper: 0.001 → 0)")
    lr_critic: float = Field(1e-3, gt=0, description="Adam, decays linearly to 0 over the run")
    batch_size: int = Field(48, ge=1, description="transitions per gradient step (paper)")
    buffer_size: int = Field(100_000, ge=1, description="replay ring capacity (transitions)")
    noise: Literal["gaussian", "ou"] = Field("gaussian", description="exploration: i.i.d. Gaussian, or OU per vehicle")
    noise_sigma: float = Field(0.5, ge=0, description="std of the noise on the acceleration (m/s²; OU: stationary)")
    noise_theta: float = Field(1.0, gt=0, description="OU mean reversion (1/s): the noise stays correlated ~1/θ s")
    warmup_transitions: int = Field(1_000, ge=1, description="no gradient step before the buffer holds this many")
    updates_per_step: int = Field(1, ge=0, description="gradient steps per environment step (0.1 s)")
    critic_hidden: int = Field(64, ge=1, description="critic MLP width (two hidden layers)")
    reward: RewardParams = Field(
        RewardParams(w_gap=2.0), description="the environment's reward weights; DDPG adds the proximity term "
        "(w_gap = 2 below gap_safe = 5 m) to the paper's three, so the critic sees a collision coming")


@dataclass
class DDPGResult:
    weights: dict[str, np.ndarray]  # actor, float32, names/shapes of common.policy.expected_shapes(hidden)
    curve: list[dict]  # one row per episode
    config: dict = field(default_factory=dict)  # the DDPGParams used, plus density, episodes, seed


# ----------------------------------------------------------------------------- pure parts
def vehicle_keys(intersection: np.ndarray, vehicle_id: np.ndarray) -> np.ndarray:
    """One int64 per vehicle of a batch of intersections (vehicle ids are unique per intersection)."""
    return np.asarray(intersection, dtype=np.int64) * _KEY_STRIDE + np.asarray(vehicle_id, dtype=np.int64)


def _match(keys: np.ndarray, among: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each key, whether it is in `among` (unique keys) and its index there (0 where absent)."""
    if among.size == 0:
        return np.zeros(keys.shape, dtype=bool), np.zeros(keys.shape, dtype=np.int64)
    order = np.argsort(among, kind="stable")
    pos = np.minimum(np.searchsorted(among, keys, sorter=order), among.size - 1)
    idx = order[pos]
    return among[idx] == keys, idx


def agent_transitions(names: list[str], states: np.ndarray, actions: np.ndarray, obs: dict, rewards: dict,
                      terminated: dict) -> tuple[np.ndarray, ...]:
    """(s, a, r, s', done) of the agents that acted, from one PettingZoo step's dicts: done is the env's
    `terminated` (exit or first collision: no bootstrapping); a truncated agent's s' is its real next state."""
    s2 = np.stack([obs[n] for n in names]).astype(np.float32)
    r = np.array([rewards[n] for n in names], dtype=np.float32)
    done = np.array([terminated[n] for n in names], dtype=np.float32)
    return states, actions, r, s2, done


class ReplayBuffer:
    """A bounded numpy ring of transitions: the newest `capacity` are kept, sampling is uniform."""

    def __init__(self, capacity: int, state_dim: int = STATE_DIM) -> None:
        self.capacity, self.size, self.head = int(capacity), 0, 0
        self.s = np.zeros((capacity, state_dim), dtype=np.float32)
        self.s2 = np.zeros((capacity, state_dim), dtype=np.float32)
        self.a = np.zeros(capacity, dtype=np.float32)
        self.r = np.zeros(capacity, dtype=np.float32)
        self.done = np.zeros(capacity, dtype=np.float32)

    def __len__(self) -> int:
        return self.size

    def add(self, s: np.ndarray, a: np.ndarray, r: np.ndarray, s2: np.ndarray, done: np.ndarray) -> None:
        n = len(a)
        if n > self.capacity:  # only the newest fit
            s, a, r, s2, done = (x[-self.capacity:] for x in (s, a, r, s2, done))
            n = self.capacity
        at = (self.head + np.arange(n)) % self.capacity
        self.s[at], self.a[at], self.r[at], self.s2[at], self.done[at] = s, a, r, s2, done
        self.head = int((self.head + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        if self.size == 0:
            raise ValueError("cannot sample an empty replay buffer")
        i = rng.integers(0, self.size, size=batch)
        return self.s[i], self.a[i], self.r[i], self.s2[i], self.done[i]


def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """θ' ← τ·θ' + (1 − τ)·θ in place: τ is the share of itself the target keeps (τ = 0.99: a slow target)."""
    t, o = list(target.parameters()), list(online.parameters())
    if len(t) != len(o):
        raise ValueError("target and online networks differ in their parameters")
    with torch.no_grad():
        torch._foreach_mul_(t, tau)
        torch._foreach_add_(t, o, alpha=1.0 - tau)


class ExplorationNoise:
    """Per-vehicle exploration noise: i.i.d. N(0, σ²), or an Ornstein-Uhlenbeck process per vehicle key
    (x ← (1 − θT)·x + σ·√(1 − (1 − θT)²)·ε: stationary std σ, lag-1 correlation 1 − θT; a new vehicle
    starts from the stationary law), so a
    vehicle explores by braking or speeding up for about 1/θ seconds rather than by per-step jitter that
    the velocity integrates away."""

    def __init__(self, kind: str, sigma: float, theta: float, dt: float, rng: np.random.Generator) -> None:
        self.kind, self.sigma, self.theta, self.dt, self.rng = kind, sigma, theta, dt, rng
        self.keys, self.x = np.zeros(0, dtype=np.int64), np.zeros(0)

    def __call__(self, keys: np.ndarray) -> np.ndarray:
        fresh = self.rng.normal(0.0, self.sigma, size=keys.shape)
        if self.kind == "gaussian":
            return fresh
        known, idx = _match(keys, self.keys)
        decay = max(0.0, 1.0 - self.theta * self.dt)
        step = self.sigma * np.sqrt(1.0 - decay**2) * self.rng.standard_normal(keys.shape)  # keeps the std at σ
        previous = self.x[idx] if self.keys.size else np.zeros(keys.shape)
        x = np.where(known, decay * previous + step, fresh)
        self.keys, self.x = keys.copy(), x
        return x


# ----------------------------------------------------------------------------- networks and learner
class Critic(nn.Module):
    """Q(s, a): a 64-64-1 ReLU MLP on the scaled state (the policy's FEATURE_SCALE) and the action / 3."""

    def __init__(self, hidden: int = 64) -> None:
        super().__init__()
        self.register_buffer("inv_scale", torch.from_numpy(1.0 / FEATURE_SCALE), persistent=False)
        self.net = nn.Sequential(
            nn.Linear(STATE_DIM + 1, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1)
        )

    def forward(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        x = torch.cat([states * self.inv_scale, (actions / ACTION_SCALE).unsqueeze(-1)], dim=-1)
        return self.net(x).squeeze(-1)


def _frozen_copy(net: nn.Module) -> nn.Module:
    """A target network: same weights, no gradients (it moves only by soft updates)."""
    return copy.deepcopy(net).requires_grad_(False)


class DDPG:
    """Actor (the project's policy), critic, their targets, Adam with linear lr decay, and the buffer."""

    def __init__(self, params: DDPGParams, hidden: int, seed: int, total_updates: int) -> None:
        self.params = params
        self.rng = np.random.default_rng(seed)
        self.actor = make_policy(seed, hidden)  # the aggregator's initial weights for this seed
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.critic = Critic(params.critic_hidden)
        self.actor_target, self.critic_target = _frozen_copy(self.actor), _frozen_copy(self.critic)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=params.lr_actor, foreach=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=params.lr_critic, foreach=True)
        self.total_updates = max(total_updates, 1)
        self.buffer = ReplayBuffer(params.buffer_size)
        self.updates = 0

    def act(self, states: np.ndarray, noise: np.ndarray, a_min: float, a_max: float) -> np.ndarray:
        """π(s) + noise, clipped to the acceleration range (what the vehicles execute)."""
        with torch.no_grad():
            a = self.actor(torch.from_numpy(np.ascontiguousarray(states, dtype=np.float32))).numpy()
        return np.clip(a + noise, a_min, a_max).astype(np.float32)

    def update(self) -> tuple[float, float]:
        """One DDPG step: critic to r + γ(1−done)Q'(s', π'(s')), actor up ∇ₐQ, then both targets soft."""
        p = self.params
        s, a, r, s2, done = (torch.from_numpy(x) for x in self.buffer.sample(p.batch_size, self.rng))
        with torch.no_grad():
            y = r + p.gamma * (1.0 - done) * self.critic_target(s2, self.actor_target(s2))
        critic_loss = nn.functional.mse_loss(self.critic(s, a), y)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        actor_loss = -self.critic(s, self.actor(s)).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        self.updates += 1
        keep = max(0.0, 1.0 - self.updates / self.total_updates)  # linear decay to 0 (paper: 0.001 → 0)
        self.actor_opt.param_groups[0]["lr"] = p.lr_actor * keep
        self.critic_opt.param_groups[0]["lr"] = p.lr_critic * keep
        soft_update(self.actor_target, self.actor, p.tau)
        soft_update(self.critic_target, self.critic, p.tau)
        return actor_loss.item(), critic_loss.item()


# ----------------------------------------------------------------------------- episodes
def run_episode(learner: DDPG, cfg: DUCFConfig, density: float, world_seed: int, episode: int) -> dict:
    """One episode of `cfg.episode_seconds` of the PettingZoo environment, its world built from
    `world_seed`; every step's agents feed the buffer and the learner trains."""
    from vehicle_interactor import IntersectionParallelEnv  # the rl extra (pettingzoo, gymnasium)

    w, p = cfg.world, learner.params
    env = IntersectionParallelEnv(cfg.model_copy(update={"reward": p.reward}), density=density)
    noise = ExplorationNoise(p.noise, p.noise_sigma, p.noise_theta, w.dt, learner.rng)
    obs, infos = env.reset(seed=world_seed)
    rewards, losses, collisions, steps, started = [], [], 0, 0, time.perf_counter()
    while env.agents:
        names = list(env.agents)
        states = np.stack([obs[n] for n in names]).astype(np.float32)
        keys = vehicle_keys(np.zeros(len(names)), np.array([infos[n]["vehicle_id"] for n in names]))
        actions = learner.act(states, noise(keys), w.a_min, w.a_max)
        obs, reward, terminated, _, infos = env.step({n: actions[i:i + 1] for i, n in enumerate(names)})
        transition = agent_transitions(names, states, actions, obs, reward, terminated)
        learner.buffer.add(*transition)
        rewards.append(transition[2])
        collisions += sum(infos[n]["collided"] for n in names)
        steps += 1
        if len(learner.buffer) >= p.warmup_transitions:
            losses += [learner.update() for _ in range(p.updates_per_step)]
    m = env.world.metrics()[0]
    flat = np.concatenate(rewards) if rewards else np.zeros(0)
    row = {
        "episode": episode,
        "return": float(flat.mean()) if flat.size else float("nan"),
        "collisions": int(m["collided"]),
        "collision_ratio": float(m["collision_ratio"]),
        "mean_velocity": float(m["mean_velocity"]),
        "discomfort_per_step": float(m["discomfort_per_step"]),
        "actor_loss": float(np.mean([x[0] for x in losses])) if losses else float("nan"),
        "critic_loss": float(np.mean([x[1] for x in losses])) if losses else float("nan"),
        "detected_collisions": collisions,  # = collisions: each collided vehicle ends its agent once
        "vehicles": int(m["vehicles"]),
        "transitions": int(flat.size),
        "steps": steps,  # environment steps (the world's, less those before the first vehicle entered)
        "updates": len(losses),
        "buffer": len(learner.buffer),
        "wall_s": time.perf_counter() - started,
    }
    log.info("ddpg_episode %s", json.dumps(row))
    return row


def train_ddpg(
    cfg: DUCFConfig, density: float, episodes: int, seed: int,
    progress: Callable[[int, int], None] | None = None, params: DDPGParams | None = None,
) -> DDPGResult:
    """Train the benchmark DDPG policy at one density for `episodes` episodes of `cfg.episode_seconds`."""
    if episodes < 1:
        raise ValueError("episodes must be ≥ 1")
    params = params or DDPGParams()
    steps = int(round(cfg.episode_seconds / cfg.world.dt))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a single-process baseline on a shared machine
    try:
        learner = DDPG(params, cfg.learning.hidden, seed, total_updates=episodes * steps * params.updates_per_step)
        curve = []
        for e in range(episodes):
            curve.append(run_episode(learner, cfg, float(density), TRAIN_SEED_BASE + 1000 * seed + e, e))
            if progress is not None:
                progress(e + 1, episodes)
    finally:
        torch.set_num_threads(threads)
    config = {**params.model_dump(), "density": float(density), "episodes": episodes, "seed": seed,
              "episode_seconds": cfg.episode_seconds, "soft_update": "target <- tau*target + (1-tau)*online"}
    return DDPGResult(weights=policy_arrays(learner.actor), curve=curve, config=config)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--density", type=float, default=1200.0, help="training density (veh/lane/hour)")
    parser.add_argument("--episodes", type=int, default=DEFAULT_EPISODES)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-seconds", type=float, default=120.0)
    parser.add_argument("--eval-seeds", type=int, default=3)
    parser.add_argument("--eval-densities", type=float, nargs="+", default=list(EVAL_DENSITIES))
    parser.add_argument("--set", dest="sets", action="append", default=[], help="config override section.key=value")
    parser.add_argument("--out", type=Path, help="write curve, evaluation and config as JSON here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    from vehicle_interactor import evaluate

    cfg = load_config(overrides=args.sets)
    started = time.perf_counter()
    result = train_ddpg(cfg, args.density, args.episodes, args.seed)
    train_s = time.perf_counter() - started
    print(f"# DDPG at {args.density:g} veh/lane/h, {args.episodes} episodes × {cfg.episode_seconds:g} s, "
          f"seed {args.seed}: {train_s:.1f} s")
    for row in result.curve:
        print("episode {episode:3d}  return {return:+.4f}  collisions {collisions:3d}  v {mean_velocity:5.2f}  "
              "disc/step {discomfort_per_step:8.2f}  actor {actor_loss:+.3f}  critic {critic_loss:.4f}  "
              "{wall_s:.2f} s".format(**row))
    rows = []
    for modes in (("model",), ("model+rule",)):
        rows += evaluate(cfg, result.weights, args.eval_densities, args.eval_seconds, args.eval_seeds, modes)
    print(f"# evaluation: held-out seeds, {args.eval_seeds} × {args.eval_seconds:g} s")
    for r in rows:
        print("{mode:10s} density {density:6.0f}  vehicles {vehicles:4d}  collided {collided:3d}  collision_ratio "
              "{collision_ratio:.4f}  v {mean_velocity:5.2f}  disc/step {discomfort_per_step:8.2f}".format(**r))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"train_s": train_s, "config": result.config, "curve": result.curve,
                                        "evaluation": rows}, indent=1))


if __name__ == "__main__":
    main()
