"""Training runs of `ducf experiment`: what each run is (`RunSpec`, `RLSpec`), how it is run once
(`Runner`: `run_up` over real processes, or the in-process DDPG benchmark, then the final model driven
on held-out seeds) and the pure readers over the JSON record each run leaves.

A run's record keeps what the figures and statistics need: per intersection the trainer's loss per
round and the vehicles' cumulative experience counters per episode (from the stats files `run_up`
writes), the experience messages the router's watcher counted, and the evaluation rows of the final
model in `model` and `model+rule` modes at every evaluation density.
"""

from __future__ import annotations

import logging
import math
import shutil
import subprocess
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

from common.runtime import event
from common.stats import VehicleStats
from experiments.profile import Profile, seed_sets
from experiments.stats import mean_ci

log = logging.getLogger("ducf.experiment")
MODES = ("model", "model+rule")  # how every trained model is driven in the evaluation (beside the rule)
INDICATORS = ("collision_ratio", "discomfort_per_step", "mean_velocity")  # safety, comfort, efficiency
LOWER_IS_BETTER = {"collision_ratio": True, "discomfort_per_step": True, "mean_velocity": False}
LOCAL_SETS = (("federation.server_lr", 1.0),)  # one trainer and η = 1: the global model is the local one
FED_DEFAULTS = {"federation.strategy": "density", "learning.discard_factor": 0.0}


def _short(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


@dataclass(frozen=True)
class RunSpec:
    """One `run_up`: its intersections, the overrides that make its variant, and its seed."""

    label: str  # the variant (runs of one label differ only in their seed)
    intersections: tuple[tuple[str, float], ...]
    overrides: tuple[tuple[str, object], ...]
    seed: int

    @property
    def name(self) -> str:
        return f"{self.label}-s{self.seed}"

    def sets(self) -> list[str]:
        return [f"{k}={_short(v)}" for k, v in self.overrides]


@dataclass(frozen=True)
class RLSpec:
    """One DDPG training (experiments.rl) at one density."""

    density: float
    seed: int

    @property
    def label(self) -> str:
        return f"ddpg-{self.density:g}"

    @property
    def name(self) -> str:
        return f"{self.label}-s{self.seed}"


def local_spec(density: float, seed: int) -> RunSpec:
    """True local training: one intersection, no federation (the server step copies its only update)."""
    return RunSpec(f"local-{density:g}", (("A", float(density)),), LOCAL_SETS, seed)


def federated_spec(intersections: Sequence[tuple[str, float]], seed: int, **overrides) -> RunSpec:
    """A federation of `intersections`; `overrides` by dotted key (e.g. `federation.strategy`) on top of
    the density strategy and p = 0, so equal variants get equal names (and are run once)."""
    merged = {**FED_DEFAULTS, **overrides}
    items = tuple(sorted(merged.items()))
    label = "fed-" + "-".join(f"{k.rsplit('.', 1)[-1]}={_short(v)}" for k, v in items)
    return RunSpec(label, tuple((x, float(d)) for x, d in intersections), items, seed)


def fleet(densities: Iterable[float]) -> tuple[tuple[str, float], ...]:
    """Intersections A, B, C … at the given densities (the launcher's default fleet for the paper's four)."""
    return tuple((chr(ord("A") + i), float(d)) for i, d in enumerate(densities))


# ----------------------------------------------------------------------------- pure readers of records
def ok(records: Iterable[dict]) -> list[dict]:
    """The records of runs that finished and were evaluated."""
    return [r for r in records if not r.get("failed")]


def indicator(record: dict, mode: str, key: str, densities: Sequence[float] | None = None) -> float:
    """One run's indicator in one mode, averaged over the evaluation densities (or the given ones)."""
    rows = [r for r in record["evaluation"] if r["mode"] == mode and (densities is None or r["density"] in densities)]
    if not rows:
        raise KeyError(f"{record.get('name')}: no {mode} evaluation rows")
    return math.fsum(r[key] for r in rows) / len(rows)


def per_run(records: Iterable[dict], mode: str, key: str, densities: Sequence[float] | None = None) -> list[float]:
    return [indicator(r, mode, key, densities) for r in ok(records)]


def performance(records: Sequence[dict], densities: Sequence[float], modes: Sequence[str] = MODES) -> dict:
    """mode → indicator → one estimate (mean and CI over the runs) per evaluation density."""
    runs = ok(records)
    if not runs:
        return {}
    return {mode: {key: [mean_ci(per_run(runs, mode, key, [d])).as_dict() for d in densities] for key in INDICATORS}
            for mode in modes}


def overall(records: Sequence[dict], modes: Sequence[str] = MODES) -> dict:
    """mode → indicator → the mean and CI over the runs of each run's average over the evaluation densities."""
    runs = ok(records)
    return {mode: {key: mean_ci(per_run(runs, mode, key)).as_dict() for key in INDICATORS} for mode in modes} if runs else {}


def rule_performance(rule_rows: Sequence[dict], densities: Sequence[float]) -> dict:
    """indicator → the rule's value per density (one evaluation on the held-out seeds: no training noise)."""
    by_density = {r["density"]: r for r in rule_rows}
    return {key: [by_density[d][key] for d in densities] for key in INDICATORS}


def rule_mean(rule_rows: Sequence[dict], key: str) -> float:
    return math.fsum(r[key] for r in rule_rows) / len(rule_rows)


def loss_curve(record: dict) -> list[float]:
    """The run's training loss per round, averaged over its intersections (rounds every trainer reported)."""
    per_x = [dict(map(tuple, x["loss"])) for x in record["train"].values()]
    rounds = sorted(set.intersection(*(set(d) for d in per_x))) if per_x else []
    return [math.fsum(d[r] for d in per_x) / len(per_x) for r in rounds]


def saving_curve(record: dict) -> list[float]:
    """Cumulative share of generated experience not uploaded, after each episode, over all intersections
    (the vehicles' own counters, published with each episode's metrics); episodes every one reported."""
    per_x = [{e["episode"]: e for e in x["episodes"]} for x in record["train"].values()]
    common = sorted(set.intersection(*(set(d) for d in per_x))) if per_x else []
    out = []
    for e in common:
        generated = sum(d[e]["generated"] for d in per_x)
        out.append(sum(d[e]["discarded"] for d in per_x) / generated if generated else 0.0)
    return out


def curve_estimates(curves: Sequence[Sequence[float | None]], dx: float = 1.0) -> list[dict]:
    """Per index i (plotted at x = (i + 1)·dx: gradient steps after round i, or episodes), the mean and CI
    over the runs' finite values there; an index where no run has one (an RL loss before its warm-up) is
    left out."""
    out = []
    for i in range(max((len(c) for c in curves), default=0)):
        values = [c[i] for c in curves if i < len(c) and c[i] is not None and math.isfinite(c[i])]
        if values:
            out.append({"x": (i + 1) * dx, **mean_ci(values).as_dict()})
    return out


def run_record(spec: RunSpec, summary: dict, episodes: dict[str, list[dict]]) -> dict:
    """What the analysis keeps of one `run_up` summary (and its vehicles' per-episode counters)."""
    xs = summary["intersections"]
    generated = sum(x["generated"] for x in xs.values())
    published = summary["by_kind"].get("experience", {}).get("messages", 0)
    code = summary["exit_codes"].get("aggregator")
    failed = None
    if code != 0 or summary.get("gave_up"):
        failed = f"aggregator exit {code}, gave up: {summary.get('gave_up')}"
    elif "global_model" not in summary:
        failed = "no global model"
    return {
        "name": spec.name, "label": spec.label, "seed": spec.seed, "intersections": [list(x) for x in spec.intersections],
        "sets": spec.sets(), "wall_s": summary["wall_s"], "rounds_completed": summary.get("rounds_completed"),
        "restarts": sum(t["restarts"] for t in summary.get("tiers", {}).values()), "failed": failed,
        "generated": generated, "uploaded": sum(x["uploaded"] for x in xs.values()), "published": published,
        "saving": (generated - published) / generated if generated else 0.0,
        "train": {x: {"density": s["density"], "loss": [list(p) for p in s["train_loss"]], "generated": s["generated"],
                      "uploaded": s["uploaded"], "discarded": s["discarded"], "stored": s["stored"],
                      "episodes": [{k: e[k] for k in ("episode", "generated", "uploaded", "discarded")}
                                   for e in episodes.get(x, [])]}
                  for x, s in xs.items()},
        "global_model": summary.get("global_model"),
    }


def vehicle_episodes(run_dir: Path, intersections: Iterable[str]) -> dict[str, list[dict]]:
    """Each vehicle interactor's episode records from the stats file `run_up` had it write."""
    out = {}
    for x in intersections:
        try:
            out[x] = VehicleStats.model_validate_json((run_dir / "stats" / f"vehicle-{x}.json").read_bytes()).episodes
        except (OSError, ValueError):
            out[x] = []
    return out


def versions() -> dict:
    """Package versions and the source commit that made a result."""
    import platform

    out = {"python": platform.python_version()}
    for name in ("ducf", "numpy", "torch", "numba", "eclipse-zenoh", "matplotlib", "pydantic", "rich", "typer"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    root = Path(__file__).resolve().parents[1]
    try:
        out["commit"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                       timeout=10).stdout.strip() or None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True,
                               text=True, timeout=10).stdout
        out["uncommitted_changes"] = bool(dirty.strip())
    except (OSError, subprocess.SubprocessError):
        out["commit"] = None
    return out


# ----------------------------------------------------------------------------- running
@dataclass
class Runner:
    """Runs each spec at most once per invocation (parts share runs: fl's local runs are il's), under
    `out/runs/NAME`, and evaluates its final model; `on_done(name)` is called after every job."""

    out: Path
    profile: Profile
    config: Path | None = None
    sets: list[str] = field(default_factory=list)  # the user's --set overrides, for every run and evaluation
    on_done: Callable[[str], None] | None = None
    records: dict[str, dict] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=lambda: {"run_up_s": 0.0, "rl_train_s": 0.0, "evaluate_s": 0.0})
    _rule: list[dict] | None = None

    def eval_config(self):
        from common.config import load_config

        return load_config(self.config, [*self.profile.run_sets(), *self.sets])

    def evaluate(self, weights) -> list[dict]:
        from vehicle_interactor import evaluate

        started = time.monotonic()
        p = self.profile
        rows = evaluate(self.eval_config(), weights, list(p.eval_densities), p.eval_seconds, p.eval_seeds, MODES)
        self.timings["evaluate_s"] += time.monotonic() - started
        return rows

    def rule_rows(self) -> list[dict]:
        """The rule on the held-out evaluation seeds at every evaluation density (once: it has no training)."""
        if self._rule is None:
            from common.policy import initial_arrays
            from vehicle_interactor import evaluate

            cfg, p = self.eval_config(), self.profile
            self._rule = evaluate(cfg, initial_arrays(0, cfg.learning.hidden), list(p.eval_densities), p.eval_seconds,
                                  p.eval_seeds, ("rule",))
        return self._rule

    def train(self, spec: RunSpec) -> dict:
        if spec.name in self.records:
            return self.records[spec.name]
        from common.model_file import read_model_file
        from deploy.launcher import run_up

        run_dir = self.out / "runs" / spec.name
        sets = [*self.profile.run_sets(), *self.sets, *spec.sets(), *seed_sets(spec.seed)]
        event(log, "experiment_run_started", name=spec.name, intersections=len(spec.intersections))
        summary = run_up(list(spec.intersections), run_dir, sets, self.config, evaluate_seconds=0, progress=False)
        self.timings["run_up_s"] += summary["wall_s"]
        record = run_record(spec, summary, vehicle_episodes(run_dir, [x for x, _ in spec.intersections]))
        shutil.rmtree(run_dir / "experience", ignore_errors=True)  # the stores: tens of MB a run, not needed after
        if not record["failed"]:
            record["evaluation"] = self.evaluate(read_model_file(summary["global_model"]))
        event(log, "experiment_run_done", logging.WARNING if record["failed"] else logging.INFO, name=spec.name,
              wall_s=summary["wall_s"], failed=record["failed"], saving=round(record["saving"], 5))
        return self._done(spec.name, record)

    def train_rl(self, spec: RLSpec) -> dict:
        if spec.name in self.records:
            return self.records[spec.name]
        from common.config import load_config
        from experiments import rl  # written alongside; imported only when the rl part runs

        p = self.profile
        cfg = load_config(self.config, [*self.sets, f"vehicle.episode_seconds={p.rl_episode_seconds}"])
        event(log, "experiment_run_started", name=spec.name, episodes=p.rl_episodes)
        started = time.monotonic()
        result = rl.train_ddpg(cfg, spec.density, p.rl_episodes, spec.seed)
        wall = time.monotonic() - started
        self.timings["rl_train_s"] += wall
        record = {"name": spec.name, "label": spec.label, "seed": spec.seed, "density": spec.density,
                  "wall_s": round(wall, 2), "failed": None, "curve": result.curve, "config": result.config,
                  "evaluation": self.evaluate(result.weights)}
        event(log, "experiment_run_done", name=spec.name, wall_s=round(wall, 2), failed=None)
        return self._done(spec.name, record)

    def _done(self, name: str, record: dict) -> dict:
        self.records[name] = record
        if self.on_done is not None:
            self.on_done(name)
        return record
