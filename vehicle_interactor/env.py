"""DUCF's intersection as environments for RL libraries: PettingZoo (every vehicle an agent) and Gymnasium.

    from vehicle_interactor.env import parallel_env     # PettingZoo Parallel API
    from vehicle_interactor.env import env              # the same through PettingZoo's AEC wrapper
    import vehicle_interactor.env, gymnasium            # importing this module registers the Gym env:
    gymnasium.make("ducf/Intersection-v0")              # one controlled vehicle among rule-driven others
                                                        # (vehicle_interactor.gym_env.IntersectionEnv)

Both step the same `World` the daemons and experiments step, through `World.observe` / `World.advance`,
so an RL library's policy drives exactly what `ducf sim` and the evaluation measure.

**Agents (PettingZoo).** The vehicles in the control zone of one intersection, named ``vehicle_<id>``
(ids in arrival order). A vehicle becomes an agent in the step it enters and stops being one when it
passes its last conflict point (exits) or in its first collision (both ``terminated``); a collided
vehicle stays in the world, driven by the rule, as an obstacle for the others. ``reset`` runs
`warmup_seconds` of rule-driven traffic and then the world until the zone holds a vehicle; if the zone
empties later, ``step`` runs the (agent-less) world on until the next vehicle enters, so ``env.agents``
is empty only when the episode is over: after ``max_cycles`` world steps past the warm-up (default
``config.episode_seconds`` = 60 s), when every remaining agent is ``truncated``.

**Observation.** The configured state (``state.features``: ``reservation`` by default, or ``paper``),
24 float32 in the layout of `common.state_layout` (ego, then neighbours and, by default, the slot
reservation); the bounds of the Box are :func:`state_bounds`. A vehicle that exits is given the observation it last acted
on (it has no next state; bootstrapping must stop there — it is ``terminated``).

**Action.** The acceleration, Box(a_min, a_max, (1,)) from ``config.world``; the world clips what lies
outside (and drives a NaN as 0), as for any driving mode.

**Reward** (:func:`step_reward`, weights in ``config.reward``): per vehicle and 0.1 s step,
``w_velocity·(v/v_max − 1) − w_jerk·(j/jerk_ref)² − w_gap·max(0, 1 − d/gap_safe)² − collision_penalty·[first
collision]``: the paper's three indicators (efficiency, comfort, safety; Section V-B), with v, j after
the step, d the distance to the nearest vehicle (off by default). Every term is ≤ 0, so leaving early
never pays less than driving on, and the penalty exceeds any discounted cost of driving on.

**Seeds.** ``reset(seed=s)`` builds the world from seed s (arrivals are the world's only randomness), so
the same seed and actions give the same episode; without a seed, the next world seed comes from a
generator seeded at the last seeded reset.

**Infos.** Per agent: ``vehicle_id``, ``lane``, ``time`` (s) and ``rule_action``, what the expert (the
configured rule) would do in this state — a demonstration for imitation learning.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping

import numpy as np

from common.config import DUCFConfig, RewardParams, WorldParams, load_config
from common.state_layout import observed_bounds
from vehicle_interactor.geometry import lane_xy
from vehicle_interactor.physics import nearest_distance
from vehicle_interactor.world import DEFAULT_ENGINE, ENGINES, StepExperience, StepOutcome, World

try:
    import gymnasium
    from gymnasium import spaces
    from pettingzoo import ParallelEnv
    from pettingzoo.utils.conversions import parallel_to_aec
except ImportError as exc:  # pragma: no cover - the message is the point
    raise ImportError(f"vehicle_interactor.env needs the rl extra: pip install 'ducf[rl]' ({exc})") from exc

log = logging.getLogger("ducf.env")
GYM_ID = "ducf/Intersection-v0"
AGENT_PREFIX = "vehicle_"
RENDER_SIZE = 400  # px, square
_GRASS, _ROAD, _MARK, _CONFLICT = (92, 140, 72), (70, 70, 74), (235, 235, 235), (240, 200, 40)
AGENT_COLOUR, OTHER_COLOUR, EGO_COLOUR, COLLIDED_COLOUR = (40, 110, 230), (190, 190, 200), (255, 140, 0), (220, 30, 30)


# ----------------------------------------------------------------------------- pure parts
def agent_name(vehicle_id: int) -> str:
    return f"{AGENT_PREFIX}{int(vehicle_id)}"


def state_bounds(config: DUCFConfig) -> tuple[np.ndarray, np.ndarray]:
    """(low, high), float32 (24,): the range of every state value the world can produce, for the configured
    layout (:func:`common.state_layout.observed_bounds` says why each bound is what it is)."""
    low, high = observed_bounds(config.world, config.state.pad_gap, config.state.features)
    return low.astype(np.float32), high.astype(np.float32)


def step_reward(velocity: np.ndarray, jerk: np.ndarray, min_gap: np.ndarray, new_collision: np.ndarray,
                weights: RewardParams, world: WorldParams) -> np.ndarray:
    """r = w_v·(v/v_max − 1) − w_j·(j/j_ref)² − w_g·max(0, 1 − d/d_safe)² − C·[first collision], per vehicle.

    v and j = Δa/T are after the step, d the centre-to-centre distance to the nearest other vehicle
    (inf once the vehicle has left). Every term is ≤ 0, so ending an episode (exit) never costs future
    reward: driving fast to the exit is what pays. C exceeds the largest discounted cost of driving on,
    so a collision is never a way out either."""
    efficiency = weights.w_velocity * (np.asarray(velocity, dtype=float) / world.v_max - 1.0)
    comfort = weights.w_jerk * (np.asarray(jerk, dtype=float) / weights.jerk_ref) ** 2
    proximity = weights.w_gap * np.maximum(0.0, 1.0 - np.asarray(min_gap, dtype=float) / weights.gap_safe) ** 2
    return efficiency - comfort - proximity - weights.collision_penalty * np.asarray(new_collision, dtype=float)


def outcome_rewards(world: World, out: StepOutcome, weights: RewardParams) -> np.ndarray:
    """step_reward of every row of an advance, the proximity term read from the fleet right after it."""
    if weights.w_gap > 0:
        gap = nearest_distance(world.fleet, world.world_params)[out.where]
    else:
        gap = np.full(out.velocity.shape, np.inf)
    return step_reward(out.velocity, out.jerk, gap, out.new_collision, weights, world.world_params)


def vehicle_bound(world: WorldParams, seconds: float) -> int:
    """An upper bound on the vehicle ids one intersection hands out in `seconds`: arrivals are at least
    headway_floor apart on each of the 4 lanes. It sizes PettingZoo's ``possible_agents``."""
    if world.headway_floor <= 0:
        raise ValueError("the environments need world.headway_floor > 0 (it bounds the number of agents)")
    return 4 * (math.floor(seconds / world.headway_floor) + 2)


def draw_intersection(world: WorldParams, lane: np.ndarray, position: np.ndarray, colours: np.ndarray,
                      size: int = RENDER_SIZE) -> np.ndarray:
    """(size, size, 3) uint8 top view, north up: the two roads, their centre lines outside the box, the
    four conflict points, and one square per vehicle at (lane, position) in `colours` ((n, 3) uint8).
    Plain numpy: no window, no plotting backend."""
    o = world.conflict_offset
    extent = world.lane_length + 2 * o
    scale = size / (2 * extent)  # px per m
    centres = (np.arange(size) + 0.5) / scale - extent  # x of each column (m); row r is at y = −centres[r]
    img = np.empty((size, size, 3), dtype=np.uint8)
    img[:] = _GRASS
    on_road = np.abs(centres) <= 2 * o
    img[:, on_road] = _ROAD
    img[on_road, :] = _ROAD
    line = np.abs(centres) <= 0.6 / scale  # the one or two pixels at the centre line
    outside = np.abs(centres) > 2 * o
    img[np.ix_(outside, line)] = _MARK
    img[np.ix_(line, outside)] = _MARK

    def square(x: float, y: float, half: float, colour) -> None:
        c, r = (x + extent) * scale, (extent - y) * scale
        c0, c1 = max(int(round(c - half)), 0), min(int(round(c + half)) + 1, size)
        r0, r1 = max(int(round(r - half)), 0), min(int(round(r + half)) + 1, size)
        img[r0:r1, c0:c1] = colour

    for x, y in ((-o, o), (-o, -o), (o, -o), (o, o)):
        square(x, y, 1.0, _CONFLICT)
    if len(lane):
        xs, ys = lane_xy(np.asarray(lane), np.asarray(position, dtype=float), o)
        half = max(world.vehicle_length * scale / 2, 2.5)
        for x, y, colour in zip(xs, ys, np.asarray(colours, dtype=np.uint8)):
            square(float(x), float(y), half, colour)
    return img


def render_world(render_mode: str | None, world: World | None, colour_of: Mapping[int, tuple[int, int, int]],
                 default=OTHER_COLOUR, size: int = RENDER_SIZE) -> np.ndarray | None:
    """An environment's render(): draw_intersection of the world's active vehicles (intersection 0),
    coloured by vehicle id (`colour_of`, else `default`; collided vehicles in red); None, with a warning,
    when the environment was made without render_mode (the Gymnasium / PettingZoo convention)."""
    if render_mode is None:
        gymnasium.logger.warn("render() without render_mode: make the env with render_mode='rgb_array'")
        return None
    if world is None:
        raise RuntimeError("render() before reset()")
    f = world.fleet
    b, lane, slot = np.nonzero(f.active)
    keep = b == 0
    lane, slot = lane[keep], slot[keep]
    ids, collided = f.vehicle_id[0, lane, slot], f.collided[0, lane, slot]
    colours = np.array([COLLIDED_COLOUR if c else colour_of.get(int(i), default) for i, c in zip(ids, collided)],
                       dtype=np.uint8).reshape(-1, 3)
    return draw_intersection(world.world_params, lane, f.position[0, lane, slot], colours, size)


def _rows(seen: StepExperience) -> dict[str, int]:
    """Agent name → row of an observation."""
    return {agent_name(v): i for i, v in enumerate(seen.vehicle_id)}


def _info(seen: StepExperience, row: int) -> dict:
    return {"vehicle_id": int(seen.vehicle_id[row]), "lane": int(seen.lane[row]), "time": float(seen.time),
            "rule_action": float(seen.rule_action[row])}


def next_world_seed(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**31 - 1))


def _check_common(density: float, engine: str, render_mode: str | None, modes: list[str]) -> None:
    if not (np.isfinite(density) and density > 0):
        raise ValueError(f"density must be > 0 veh/lane/hour, got {density}")
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; expected one of {', '.join(ENGINES)}")
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"render_mode must be None or one of {modes}, got {render_mode!r}")


# ----------------------------------------------------------------------------- PettingZoo
class IntersectionParallelEnv(ParallelEnv):
    """Every vehicle in the control zone of one intersection is an agent (see the module docstring)."""

    metadata = {"name": "ducf_intersection_v0", "render_modes": ["rgb_array"], "render_fps": 10, "is_parallelizable": True}

    def __init__(self, config: DUCFConfig | None = None, density: float = 1200.0, episode_seconds: float | None = None,
                 warmup_seconds: float = 0.0, engine: str = DEFAULT_ENGINE, render_mode: str | None = None) -> None:
        self.config = config if config is not None else load_config()
        _check_common(density, engine, render_mode, self.metadata["render_modes"])
        if warmup_seconds < 0:
            raise ValueError("warmup_seconds must be ≥ 0")
        dt = self.config.world.dt
        seconds = self.config.episode_seconds if episode_seconds is None else episode_seconds
        self.density, self.engine, self.render_mode = float(density), engine, render_mode
        self.warmup_steps = int(round(warmup_seconds / dt))
        self.max_cycles = max(1, int(round(seconds / dt)))  # world steps past the warm-up; parallel_api_test sets it
        low, high = state_bounds(self.config)
        self._bounds = (low, high)
        self._observation_spaces: dict[str, spaces.Box] = {}
        self._action_spaces: dict[str, spaces.Box] = {}
        self._rng, self._seed = np.random.default_rng(), None
        self.world: World | None = None
        self.agents: list[str] = []
        self._seen: StepExperience | None = None
        self._retired: set[int] = set()  # ids of collided vehicles: in the world, no longer agents

    @property
    def possible_agents(self) -> list[str]:
        """Every name an episode of this length can produce (vehicle ids are handed out on arrival)."""
        seconds = (self.warmup_steps + self.max_cycles + 1) * self.config.world.dt
        return [agent_name(i) for i in range(vehicle_bound(self.config.world, seconds))]

    def observation_space(self, agent: str) -> spaces.Box:
        """One Box per agent, the same object on every call (PettingZoo seeds spaces per agent)."""
        if agent not in self._observation_spaces:
            self._observation_spaces[agent] = spaces.Box(*self._bounds, dtype=np.float32, seed=self._space_seed(agent, 0))
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        if agent not in self._action_spaces:
            w = self.config.world
            self._action_spaces[agent] = spaces.Box(w.a_min, w.a_max, shape=(1,), dtype=np.float32, seed=self._space_seed(agent, 1))
        return self._action_spaces[agent]

    def _space_seed(self, agent: str, kind: int) -> int | None:
        """A space's sampling seed from the last seeded reset and the agent: agents that appear mid-episode
        sample the same actions in two runs of one seed."""
        if self._seed is None:
            return None
        return int(np.random.SeedSequence([self._seed, kind, int(agent[len(AGENT_PREFIX):])]).generate_state(1)[0])

    # -------------------------------------------------------------- episode
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng, self._seed = np.random.default_rng(seed), int(seed)
            for kind, cache in enumerate((self._observation_spaces, self._action_spaces)):
                for agent, space in cache.items():
                    space.seed(self._space_seed(agent, kind))
            world_seed = int(seed)
        else:
            world_seed = next_world_seed(self._rng)
        self.world = World(self.config, [self.density], seed=world_seed, engine=self.engine)
        for _ in range(self.warmup_steps):
            self.world.step("rule")
        self._end_step = self.warmup_steps + self.max_cycles
        self._retired = set()
        self._seen = self.world.observe()
        self._run_until_someone_enters()
        self.agents = self._live_names(self._seen)
        log.debug("reset seed=%s agents=%d", world_seed, len(self.agents))
        return self._observations(self._seen, self.agents), self._infos(self._seen, self.agents)

    def step(self, actions: Mapping[str, np.ndarray]):
        if self.world is None or not self.agents:
            raise RuntimeError("the episode is over (or never began): call reset()")
        if set(actions) != set(self.agents):
            raise ValueError(f"step needs one action for each of the {len(self.agents)} agents and no other; missing "
                             f"{sorted(set(self.agents) - set(actions))[:5]}, unknown {sorted(set(actions) - set(self.agents))[:5]}")
        seen, acting = self._seen, self.agents
        row_of = _rows(seen)
        action = seen.rule_action.copy()  # retired (collided) vehicles follow the rule
        for name in acting:
            action[row_of[name]] = float(np.asarray(actions[name], dtype=float).reshape(-1)[0])
        out = self.world.advance(action)
        reward = outcome_rewards(self.world, out, self.config.reward)
        self._retired.update(int(v) for v in seen.vehicle_id[out.new_collision])
        time_up = self.world.step_index >= self._end_step
        self._seen = nxt = self.world.observe()
        next_row = _rows(nxt)
        obs, rewards, terminated, truncated, infos = {}, {}, {}, {}, {}
        for name in acting:
            i, j = row_of[name], next_row.get(name)
            done = bool(out.exited[i] or out.new_collision[i])
            where, row = (nxt, j) if j is not None else (seen, i)  # an exited vehicle keeps its last observation
            obs[name], rewards[name] = where.state[row], float(reward[i])
            terminated[name], truncated[name] = done, time_up and not done
            infos[name] = {**_info(where, row), "exited": bool(out.exited[i]), "collided": bool(out.new_collision[i])}
        if time_up:
            self.agents = []
            return obs, rewards, terminated, truncated, infos
        if not self._live_names(nxt):
            self._run_until_someone_enters()
            nxt = self._seen
        self.agents = self._live_names(nxt)
        newcomers = [n for n in self.agents if n not in obs]
        for name, info in self._infos(nxt, newcomers).items():
            obs[name], rewards[name], terminated[name], truncated[name], infos[name] = nxt.state[_rows(nxt)[name]], 0.0, False, False, info
        return obs, rewards, terminated, truncated, infos

    def _run_until_someone_enters(self) -> None:
        """Step the world (only retired vehicles in it, driven by the rule) until an agent is in the zone
        or the time is up."""
        while not self._live_names(self._seen) and self.world.step_index < self._end_step:
            self.world.advance(self._seen.rule_action)
            self._seen = self.world.observe()

    def _live_names(self, seen: StepExperience) -> list[str]:
        return [agent_name(v) for v in seen.vehicle_id if int(v) not in self._retired]

    def _observations(self, seen: StepExperience, names: list[str]) -> dict[str, np.ndarray]:
        row_of = _rows(seen)
        return {n: seen.state[row_of[n]] for n in names}

    def _infos(self, seen: StepExperience, names: list[str]) -> dict[str, dict]:
        row_of = _rows(seen)
        return {n: _info(seen, row_of[n]) for n in names}

    def render(self):
        """The intersection as an RGB array: agents blue, collided vehicles red."""
        return render_world(self.render_mode, self.world, {int(n[len(AGENT_PREFIX):]): AGENT_COLOUR for n in self.agents})

    def close(self) -> None:
        self.world = None


def parallel_env(**kwargs) -> IntersectionParallelEnv:
    """The PettingZoo Parallel environment (keyword arguments of IntersectionParallelEnv)."""
    return IntersectionParallelEnv(**kwargs)


def env(**kwargs):
    """The same environment through PettingZoo's AEC interface (`parallel_to_aec`)."""
    return parallel_to_aec(parallel_env(**kwargs))


raw_env = IntersectionParallelEnv

if GYM_ID not in gymnasium.registry:
    gymnasium.register(id=GYM_ID, entry_point="vehicle_interactor.gym_env:IntersectionEnv")
