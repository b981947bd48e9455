"""How big `ducf experiment` runs: the full profile (fits 30 minutes on a 2-core machine) and `--quick`.

Every training run of a part is one `run_up` (real processes over Zenoh); the sizes below are the only
place rounds, seeds, densities and evaluation lengths are chosen, and `results.json` records them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

PAPER_TRAIN_DENSITIES = (300.0, 900.0, 1500.0, 2100.0)
PAPER_EVAL_DENSITIES = tuple(float(d) for d in range(300, 2101, 300))


@dataclass(frozen=True)
class Profile:
    name: str
    seeds: int  # independent training runs per variant (learning.seed = k, vehicle.seed = k + 1)
    rounds: int  # federated rounds of every run
    local_steps: int  # gradient steps per round; the lr decays 0.001 → 0 over rounds × local_steps
    train_densities: tuple[float, ...]  # il: one local run per density; fl: the federation's intersections
    eval_densities: tuple[float, ...]
    eval_seconds: float  # simulated seconds per held-out seed and density
    eval_seeds: int
    discard_factors: tuple[float, ...]  # selection's p values (0 is shared with fl's density run)
    rl_episodes: int
    rl_episode_seconds: float
    rule_seeds: int  # the rule sweep's world seeds 1 … N per density
    rule_seconds: float
    extra_sets: tuple[str, ...] = ()  # overrides every run gets (besides rounds, steps and seeds)

    @property
    def total_steps(self) -> int:
        return self.rounds * self.local_steps

    def run_sets(self) -> list[str]:
        """The overrides every training run of this profile gets."""
        return [f"federation.rounds={self.rounds}", f"federation.local_steps={self.local_steps}",
                f"learning.total_steps={self.total_steps}", "vehicle.engine=compiled", *self.extra_sets]

    def with_seeds(self, seeds: int | None) -> Profile:
        return self if seeds is None else replace(self, seeds=seeds)

    def as_dict(self) -> dict:
        return {**asdict(self), "total_steps": self.total_steps}


def seed_sets(seed: int) -> list[str]:
    """The overrides that make training run `seed` independent of the others (its aggregator's initial
    model, trainer sampling and the vehicles' arrivals)."""
    return [f"learning.seed={seed}", f"vehicle.seed={seed + 1}"]


# 10 rounds × 300 steps: 3,000 gradient steps a run, half the paper's 6,000, and DDPG 5 episodes × 60 s:
# the 300 simulated seconds of experience an IL run's trainer learns from. A first full run with 3,600
# steps, 10 DDPG episodes and 120 s evaluations took 45 minutes on this 2-core machine while other work
# loaded it (load average 4 to 12), the training runs taking 78 % of it; hence the smaller sizes here.
FULL = Profile(
    name="full", seeds=3, rounds=10, local_steps=300, train_densities=PAPER_TRAIN_DENSITIES,
    eval_densities=PAPER_EVAL_DENSITIES, eval_seconds=60.0, eval_seeds=3,
    discard_factors=(0.0, 0.01, 0.02, 0.05, 0.1, 0.2), rl_episodes=5, rl_episode_seconds=60.0,
    rule_seeds=20, rule_seconds=300.0,
)
# the whole pipeline in a few minutes: two densities, two rounds of 60 steps, two seeds
QUICK = Profile(
    name="quick", seeds=2, rounds=2, local_steps=60, train_densities=(300.0, 2100.0),
    eval_densities=(300.0, 2100.0), eval_seconds=20.0, eval_seeds=1,
    discard_factors=(0.0, 0.1), rl_episodes=2, rl_episode_seconds=10.0, rule_seeds=2, rule_seconds=30.0,
    extra_sets=("learning.publish_every=20",),
)
PROFILES = {p.name: p for p in (FULL, QUICK)}
