"""The one place DUCF's configuration lives.

Every tier reads a :class:`DUCFConfig`: pydantic models carrying the paper's defaults (Table
"Experimental Parameters", Table "Parameters for Neural Networks") plus the choices docs/ARCHITECTURE.md and
docs/DESIGN-CHOICES.md make where the paper is silent. A config loads from a TOML file whose tables
mirror the sections below (``[world]``, ``[rule]`` …) and takes dotted overrides from the command line
(``--set rule.variant=paper``).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from common.state_layout import DEFAULT_FEATURES, DEFAULT_PAD_GAP, NEIGHBOURS, StateFeatures

STRATEGY_NAMES = ("density", "uniform", "samples", "median", "trimmed_mean")  # cloud_aggregator.strategies has one each
ENGINES = ("compiled", "numpy")  # how a vehicle_interactor.world.World steps: numba kernels, or the numpy reference


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names it."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class WorldParams(_Section):
    """The intersection (docs/ARCHITECTURE.md, "World")."""

    lane_length: float = Field(150.0, gt=0, description="entry distance to the centre (m)")
    conflict_offset: float = Field(5.0, gt=0, description="conflict points at ±offset from centre (m)")
    vehicle_length: float = Field(2.0, gt=0)
    collision_distance: float = Field(2.0, gt=0, description="centre-to-centre collision distance (m)")
    v_min: float = Field(6.0, ge=0)
    v_max: float = Field(13.0, gt=0)
    v_init: float = Field(10.0, gt=0)
    a_min: float = Field(-3.0, lt=0)
    a_max: float = Field(3.0, gt=0)
    dt: float = Field(0.1, gt=0, le=1.0, description="step T (s)")
    headway_floor: float = Field(1.0, ge=0, description="minimum headway between Poisson arrivals (s)")
    entry_gap: float = Field(10.0, ge=0, description="an arrival enters once its lane's last vehicle is this far in (m)")

    @model_validator(mode="after")
    def _check_ranges(self) -> "WorldParams":
        if not self.v_min < self.v_max:
            raise ValueError("v_min must be below v_max")
        if not self.v_min <= self.v_init <= self.v_max:
            raise ValueError("v_init must lie in [v_min, v_max]")
        if self.lane_length <= self.conflict_offset:
            raise ValueError("lane_length must exceed conflict_offset")
        return self

    @property
    def exit_position(self) -> float:
        """Control ends once a vehicle has passed its last conflict point."""
        return -self.conflict_offset

    @property
    def road_length(self) -> float:
        """l_road of Eq. (metric_eff): the controlled path, entry to last conflict point."""
        return self.lane_length + self.conflict_offset


class RuleParams(_Section):
    """The expert: `paper` is Eqs. 8–12 as written, `default` the collision-free reservation expert."""

    variant: Literal["default", "paper"] = "default"
    # Safety value, Eqs. 8–12 (paper's table)
    alpha_s: float = 10.0
    beta_s: float = 10.0
    alpha_t: float = 1.5
    beta_t: float = 2.0
    alpha_acc: float = 1.5
    beta_acc: float = 12.0
    lambda_acc: float = 0.2
    sv_max: float = 20.0
    sv_min: float = -20.0
    eta: float = Field(3.0, gt=0)
    d_threshold: float = Field(10.0, gt=0)
    entry_override: bool = True
    entry_zone: float = Field(50.0, ge=0, description="the authors' same-lane override acts more than this far out (m)")
    arrival_time_filter: float | None = Field(None, gt=0, description="skip crossing vehicles whose CP arrival differs by more (s)")
    # Default expert: conflict-point time slots (docs/DESIGN-CHOICES.md)
    slot_separation: float = Field(0.45, gt=0, description="min time between two crossing vehicles at a conflict point (s)")
    lane_headway: float = Field(0.8, gt=0, description="min time between same-lane vehicles at their first conflict point (s)")
    shield_slot_tolerance: float = Field(
        0.1, ge=0, description="safety fallback: the rule takes over a model-driven vehicle this far off its slot (s)")
    shield_zone_margin: float = Field(3.0, ge=0, description="safety fallback: the rule drives from this far before the conflict zone (m)")
    shield_max_deviation: float = Field(
        1.0, gt=0, description="safety fallback: the rule takes over where the model's action differs from its own by more (m/s²)")
    comfort_accel: float = Field(2.0, gt=0, description="acceleration the planned profile uses (m/s²)")
    jerk_limit: float = Field(5.0, gt=0, description="max |Δa|/T of the default expert (m/s³)")
    tracking_gain: float = Field(1.5, gt=0, description="speed-tracking gain (1/s)")
    plan_margin: float = Field(0.05, ge=0, description="slack added to the earliest feasible slot (s)")
    follow_min_gap: float = Field(2.0, ge=0, description="same-lane standstill gap of the safety bound (m)")
    follow_time_gap: float = Field(0.4, ge=0, description="same-lane time gap of the safety bound (s)")


class StateParams(_Section):
    """The state a model reads (common.state_layout: sizes, names, scaling and ranges of every value)."""

    n_neighbors: Literal[NEIGHBOURS] = Field(NEIGHBOURS, description="d = 4·(1+n) = 24 is fixed by the wire format")
    pad_gap: float = Field(DEFAULT_PAD_GAP, description="gap feature of an absent neighbour (m)")
    features: StateFeatures = Field(
        DEFAULT_FEATURES,
        description="reservation (default): ego + 4 neighbours + the ego's slot reservation, what the default expert "
        "decides from — the model alone then drives without collisions "
        "(docs/DESIGN-CHOICES.md, 'The learned policy'); paper: ego + 5 neighbours, the paper's state; d = 24 either way",
    )


class LearningParams(_Section):
    batch_size: int = Field(48, ge=2)
    lr: float = Field(1e-3, gt=0)
    lr_final: float = Field(0.0, ge=0)
    total_steps: int = Field(6000, ge=1, description="gradient steps over which lr decays linearly to lr_final")
    steps_per_sim_second: float = Field(10.0, gt=0, description="gradient steps per simulated second of experience")
    discard_factor: float = Field(0.0, ge=0, lt=1, description="p of Eq. 13")
    selection: Literal["loss", "adaptive"] = Field(
        "loss", description="loss: Eq. 13 alone; adaptive: also skip a vehicle's near-duplicate steps (docs/DESIGN-CHOICES.md)")
    novelty_min_change: float = Field(
        0.03, ge=0, description="adaptive: upload a step that changed by more than this (mean scaled state change, or action/3)")
    novelty_high_loss: float = Field(0.2, ge=0, description="adaptive: always upload a step whose loss exceeds this")
    mix_epsilon: float = Field(0.5, ge=0, le=1, description="ε of Eq. (weighted_operation)")
    hidden: int = Field(64, ge=1)
    seed: int = 0
    publish_every: int = Field(50, ge=1, description="gradient steps between model/threshold publications to vehicles")
    max_lead_s: float = Field(2.0, ge=0, description="sim seconds a vehicle interactor may run ahead of its trainer's steps (0: free)")
    init_model_file: str | None = Field(None, description="a fresh trainer starts from this model file (`ducf trainer --model`)")
    dagger_rounds: int = Field(
        3, ge=1, description="mode dagger: the model drives a share min(1, global version / this) of the vehicles")
    shield: bool = Field(True, description="mode dagger: the rule takes over where the model's action would break "
                                           "the vehicle's reservation or headway")


class RewardParams(_Section):
    """Per-vehicle reward of the PettingZoo / Gymnasium environments (`vehicle_interactor.env`): the paper's
    three indicators (Section V-B) as a cost per 0.1 s step, every term ≤ 0 so that leaving the zone early
    never costs reward (docs/DESIGN-CHOICES.md, "Environments for RL libraries")."""

    w_velocity: float = Field(1.0, ge=0, description="efficiency: weight on v/v_max − 1 after the step")
    w_jerk: float = Field(0.1, ge=0, description="comfort: weight on (j / jerk_ref)², j = Δa/T")
    jerk_ref: float = Field(10.0, gt=0, description="jerk scale (m/s³): j² = 100 is the paper's discomfort level")
    collision_penalty: float = Field(50.0, ge=0, description="safety: subtracted on a vehicle's first collision (it ends the agent)")
    w_gap: float = Field(0.0, ge=0, description="optional shaping on max(0, 1 − d/gap_safe)², d: nearest vehicle (m); 0: off")
    gap_safe: float = Field(5.0, gt=0, description="distance below which the shaping term costs (m; collisions are < 2 m)")


class VehicleParams(_Section):
    """The vehicle interactor daemon."""

    mode: Literal["rule", "model", "model+rule", "dagger"] = Field(
        "dagger", description="driving mode; dagger: a growing share of vehicles driven by the model under the rule's "
                            "safety fallback, every state labelled by the rule (learning from the states the model visits)")
    episode_seconds: float | None = Field(
        None, gt=0, description="simulated seconds per episode, metrics published after each (default: one round's worth)"
    )
    episodes: int = Field(0, ge=0, description="episodes to run; 0 runs until stopped")
    realtime: bool = Field(False, description="step at 10 Hz wall clock instead of as fast as possible")
    batched: bool = Field(False, description="one experience_batch message per step instead of one message per vehicle")
    engine: Literal[ENGINES] = Field(
        "numpy", description="this daemon's world step: numpy, the reference (~70 MB a process, numba never imported), "
        "or compiled, numba kernels (a third faster rounds, ~170 MB); a World built in-process (ducf sim, eval, the "
        "experiments, the environments) steps compiled whatever this says "
        "(docs/DESIGN-CHOICES.md, 'Engine of the vehicle interactor.')")
    seed: int = 1
    model_file: str | None = Field(None, description="drive this model file (`ducf vehicle --model`) until a newer model arrives")
    learn: bool = Field(True, description="upload experience and pace on the trainer; false: only drive (a deployment)")
    snapshot_hz: float = Field(4.0, ge=0, le=50, description="snapshots of the vehicles per wall-clock second while a "
                               "viewer (`ducf dashboard`) subscribes; none while nobody does; 0: never")


class FederationParams(_Section):
    rounds: int = Field(10, ge=1)
    strategy: Literal[STRATEGY_NAMES] = "density"
    trim_fraction: float = Field(
        0.2, ge=0, lt=0.5, description="β of trimmed_mean: ⌊β·N⌋ smallest and largest values dropped per coordinate"
    )
    update_norm_bound: float | None = Field(
        None, gt=0, description="clip each local model's L2 distance to the global model to this before aggregating (None: off)"
    )
    server_lr: float = Field(0.9, gt=0, le=1, description="η of the server step (docs/ARCHITECTURE.md, 'Learning')")
    round_deadline_s: float = Field(60.0, gt=0)
    quorum: int = Field(1, ge=1, description="fewest updates a round may be aggregated from at its deadline")
    expected_trainers: int = Field(0, ge=0, description="trainers to wait for before round 0 (0: the quorum)")
    max_round_retries: int = Field(3, ge=0, description="rounds re-run after a missed quorum before giving up")
    local_steps: int = Field(600, ge=1, description="gradient steps an edge trainer takes per round (10 × 600 = the paper's 6000)")
    checkpoint_dir: str = "runs/aggregator"
    linger: bool = Field(False, description="after the last round, keep serving the global model until stopped")


class StoreParams(_Section):
    path: str = Field("runs/experience", description="directory of the experience stores: one SQLite file per intersection")
    max_records: int = Field(200_000, ge=1, description="oldest records are dropped past this")


class SecurityParams(_Section):
    """Signatures on round starts, models and updates (common/signing.py; `ducf keys init DIR` makes the files)."""

    signing_key: str | None = Field(None, description="this daemon's private key file (aggregator, trainer-X): it signs what it sends")
    trusted_keys: str | None = Field(None, description="public.json of the key set: round starts, models and updates must carry a valid signature")


class ZenohParams(_Section):
    mode: Literal["client", "peer", "router"] = "client"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    shared_memory: bool = False
    tls_root_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None


class LimitsParams(_Section):
    """What a received message may claim (docs/DESIGN-CHOICES.md, "Trust boundary"); physical limits come from [world]."""

    max_density: float = Field(10_000.0, gt=0, description="largest Dₙ (veh/lane/hour) an update may report")
    max_sim_time_s: float = Field(1e8, gt=0, description="largest simulated time any message may carry (s)")
    max_weight_abs: float = Field(1e3, gt=0, description="largest |weight| a received model may hold")
    max_round_step: int = Field(3, ge=1, description="a trainer joins rounds at most this far past the last it took part in")
    max_version_step: int = Field(1000, ge=1, description="a vehicle takes edge models at most this many versions past its own")
    max_deadline_s: float = Field(86_400.0, gt=0, description="longest round deadline a RoundStart may ask for (s)")
    clock_slack_s: float = Field(5.0, ge=0, description="how far past trained time + max_lead_s a vehicle clock may run (s)")
    max_inbox: int = Field(100_000, ge=1, description="experiences a trainer buffers between store writes; more are refused")
    max_tracked_vehicles: int = Field(10_000, ge=1, description="vehicles a vehicle interactor keeps per-vehicle counters for")
    max_trainers: int = Field(1024, ge=1, description="live trainers the aggregator tracks")
    max_batch_vehicles: int = Field(10_000, ge=1, description="vehicles one experience_batch message may carry (its wire cap follows)")


class DUCFConfig(_Section):
    """Everything, by section; `episode_seconds` defaults to the simulated time one round trains on."""

    world: WorldParams = WorldParams()
    rule: RuleParams = RuleParams()
    state: StateParams = StateParams()
    learning: LearningParams = LearningParams()
    vehicle: VehicleParams = VehicleParams()
    federation: FederationParams = FederationParams()
    store: StoreParams = StoreParams()
    zenoh: ZenohParams = ZenohParams()
    security: SecurityParams = SecurityParams()
    limits: LimitsParams = LimitsParams()
    reward: RewardParams = RewardParams()

    @property
    def episode_seconds(self) -> float:
        if self.vehicle.episode_seconds is not None:
            return self.vehicle.episode_seconds
        return self.federation.local_steps / self.learning.steps_per_sim_second


def _parse_value(text: str) -> Any:
    """A command-line value read as TOML when it parses (numbers, booleans, arrays), else as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data: dict[str, Any], overrides: list[str] | dict[str, Any]) -> dict[str, Any]:
    """Dotted overrides (``section.key=value`` strings, or a mapping) on top of a config dict."""
    items = overrides.items() if isinstance(overrides, dict) else (split_override(o) for o in overrides)
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for dotted, value in items:
        section, _, key = dotted.partition(".")
        if not key:
            raise ConfigError(f"override {dotted!r} must be section.key=value")
        out.setdefault(section, {})[key] = value
    return out


def split_override(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise ConfigError(f"override {text!r} must be section.key=value")
    key, _, value = text.partition("=")
    return key.strip(), _parse_value(value.strip())


def load_config(path: str | Path | None = None, overrides: list[str] | dict[str, Any] | None = None) -> DUCFConfig:
    """Defaults ← TOML file ← overrides; any bad value raises :class:`ConfigError` naming it."""
    data: dict[str, Any] = {}
    if path is not None:
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError as exc:
            raise ConfigError(f"config file {path} not found") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {path}: {exc}") from exc
    data = apply_overrides(data, overrides or [])
    try:
        return DUCFConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise ConfigError(f"bad config value {where}: {first['msg']}") from exc
