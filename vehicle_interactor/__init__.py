"""Vehicle interactor tier: the intersection world and its pure parts (geometry, fleet, cyber lane,
rule, physics, metrics), experience selection, the VI daemon.

What this module exports is the tier's public surface: deploy/, experiments/ and benchmarks/ import
these names from ``vehicle_interactor`` and never its submodules (pyproject.toml, [tool.importlinter];
docs/ARCHITECTURE.md, "Who may import what"), so the modules behind them can be split or renamed
without touching the commands and experiments that drive the world.

``IntersectionParallelEnv`` (the PettingZoo environment) needs the rl extra, so it is imported on first
use rather than with the package; the daemon is not exported at all: it is started as a process.
"""

from vehicle_interactor.evaluation import EVAL_MODES, HELD_OUT_SEED, evaluate
from vehicle_interactor.geometry import LANE_NAMES, N_LANES, lane_xy
from vehicle_interactor.sumo_backend import BASELINE_JUNCTIONS, SUMO_MODES, check_backend, free_flow_time, run_sumo, with_delays
from vehicle_interactor.sumo_network import APPROACHES, NetworkSpec, build_network, sumo_tool
from vehicle_interactor.world import StepExperience, World

__all__ = [
    "APPROACHES", "BASELINE_JUNCTIONS", "EVAL_MODES", "HELD_OUT_SEED", "IntersectionParallelEnv", "LANE_NAMES", "N_LANES",
    "NetworkSpec", "SUMO_MODES", "StepExperience", "World", "build_network", "check_backend", "evaluate", "free_flow_time",
    "lane_xy", "run_sumo", "sumo_tool", "with_delays",
]


def __getattr__(name: str):
    """``IntersectionParallelEnv`` on first use: its module imports gymnasium and pettingzoo (the rl extra)
    and registers the Gym environment, which a plain vehicle interactor must not need."""
    if name == "IntersectionParallelEnv":
        from vehicle_interactor.env import IntersectionParallelEnv

        return IntersectionParallelEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
