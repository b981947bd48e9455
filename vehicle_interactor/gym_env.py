"""``ducf/Intersection-v0``: one controlled vehicle at a time among rule- or model-driven others (Gymnasium).

    import gymnasium, vehicle_interactor.env   # importing vehicle_interactor.env (or this module) registers it
    env = gymnasium.make("ducf/Intersection-v0", density=1500.0, render_mode="rgb_array")

**The ego.** ``reset`` builds the world from the seed, runs `warmup_seconds` (default 20 s) of traffic so
the zone is as busy as it is in steady state, and then the world on until the next vehicle enters the
control zone: that vehicle is the ego for the whole episode, from its entry at 150 m to its exit past the
last conflict point. Everyone else is driven by `others`: ``rule`` (the configured expert, default),
``model`` or ``model+rule`` (Eq. weighted_operation) with `others_model` (a callable states → actions,
e.g. `common.policy.NumpyPolicy`, or a model file path).

**Episode.** ``terminated`` when the ego exits or in its first collision (the reward then carries the
collision penalty). ``truncated`` only after `max_episode_seconds` of control (60 s): with v ≥ v_min = 6
m/s a trip lasts at most 155 m / 6 m/s ≈ 26 s, so truncation is a guard for configs with v_min = 0.
Observation, action, reward (`config.reward`) and infos are those of the PettingZoo environment
(`vehicle_interactor.env`), for the ego's row.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import gymnasium
import numpy as np
from gymnasium import spaces

from common.config import DUCFConfig, load_config
from vehicle_interactor.env import (EGO_COLOUR, _check_common, _info, _rows, agent_name, next_world_seed,
                                    outcome_rewards, render_world, state_bounds)
from vehicle_interactor.rule import mix_actions
from vehicle_interactor.world import DEFAULT_ENGINE, StepExperience, World

OTHERS = ("rule", "model", "model+rule")
NO_ENTRY_SECONDS = 3600.0  # reset gives up when no vehicle enters for this long (a density near 0)


def load_policy(model: Callable[[np.ndarray], np.ndarray] | str | Path, hidden: int) -> Callable[[np.ndarray], np.ndarray]:
    """A callable policy as given, or a NumpyPolicy read from a model file."""
    if callable(model):
        return model
    from common.model_file import read_model_file
    from common.policy import NumpyPolicy

    return NumpyPolicy(read_model_file(model), hidden=hidden)


class IntersectionEnv(gymnasium.Env):
    """One controlled vehicle among the others of one intersection (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: DUCFConfig | None = None, density: float = 1200.0, warmup_seconds: float = 20.0,
                 others: str = "rule", others_model: Callable[[np.ndarray], np.ndarray] | str | Path | None = None,
                 engine: str = DEFAULT_ENGINE, render_mode: str | None = None, max_episode_seconds: float = 60.0) -> None:
        self.config = config if config is not None else load_config()
        _check_common(density, engine, render_mode, self.metadata["render_modes"])
        if others not in OTHERS:
            raise ValueError(f"others must be one of {', '.join(OTHERS)}, got {others!r}")
        if others != "rule" and others_model is None:
            raise ValueError(f"others={others!r} needs others_model")
        if warmup_seconds < 0 or max_episode_seconds <= 0:
            raise ValueError("warmup_seconds must be ≥ 0 and max_episode_seconds > 0")
        dt = self.config.world.dt
        self.density, self.engine, self.render_mode, self.others = float(density), engine, render_mode, others
        self.model = None if others_model is None else load_policy(others_model, self.config.learning.hidden)
        self.warmup_steps = int(round(warmup_seconds / dt))
        self.max_steps = max(1, int(round(max_episode_seconds / dt)))
        self.observation_space = spaces.Box(*state_bounds(self.config), dtype=np.float32)
        w = self.config.world
        self.action_space = spaces.Box(w.a_min, w.a_max, shape=(1,), dtype=np.float32)
        self.world: World | None = None
        self.ego: int | None = None  # the ego's vehicle id
        self._seen: StepExperience | None = None
        self._row: int | None = None  # the ego's row of _seen; None once the episode has ended
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.world = World(self.config, [self.density], seed=next_world_seed(self.np_random), engine=self.engine)
        limit = self.warmup_steps + int(round(NO_ENTRY_SECONDS / self.config.world.dt))
        before: set[int] = set()
        while True:
            seen = self.world.observe()
            ids = seen.vehicle_id.tolist()
            entered = [v for v in ids if v not in before]
            if self.world.step_index >= self.warmup_steps and entered:
                break
            if self.world.step_index >= limit:
                raise RuntimeError(f"no vehicle entered within {NO_ENTRY_SECONDS:g} s at density {self.density:g}")
            self.world.advance(self._others_actions(seen))
            before = set(ids)
        self.ego, self._seen, self._steps = min(entered), seen, 0
        self._row = _rows(seen)[agent_name(self.ego)]
        return seen.state[self._row], _info(seen, self._row)

    def step(self, action):
        if self._row is None:
            raise RuntimeError("the episode is over (or never began): call reset()")
        seen, row = self._seen, self._row
        actions = self._others_actions(seen)
        actions[row] = float(np.asarray(action, dtype=float).reshape(-1)[0])
        out = self.world.advance(actions)
        reward = float(outcome_rewards(self.world, out, self.config.reward)[row])
        self._steps += 1
        terminated = bool(out.exited[row] or out.new_collision[row])
        truncated = not terminated and self._steps >= self.max_steps
        nxt = self.world.observe()
        j = _rows(nxt).get(agent_name(self.ego))
        where, at = (nxt, j) if j is not None else (seen, row)  # after its exit the ego keeps its last observation
        info = {**_info(where, at), "exited": bool(out.exited[row]), "collided": bool(out.new_collision[row])}
        self._seen, self._row = nxt, (None if terminated or truncated else j)
        return where.state[at], reward, terminated, truncated, info

    def _others_actions(self, seen: StepExperience) -> np.ndarray:
        """Every row's action under the others' driver (the ego's row is then overwritten)."""
        if self.others == "rule" or seen.vehicle_id.size == 0:
            return seen.rule_action.copy()
        a_model = np.asarray(self.model(seen.state), dtype=float).reshape(-1)
        return np.array(mix_actions(self.others, seen.rule_action, a_model, self.config.learning.mix_epsilon), dtype=float)

    def render(self):
        """The intersection as an RGB array: the ego orange, the others grey, collided vehicles red."""
        return render_world(self.render_mode, self.world, {} if self.ego is None else {self.ego: EGO_COLOUR})

    def close(self) -> None:
        self.world = None
