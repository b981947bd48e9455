"""What a daemon's stats say, and the summary `ducf up` writes from them, as typed models.

A daemon's ``stats()`` travels three ways: answered on ``ducf/stats/{role}/{id}`` (``ducf status``, the
dashboard's poll, with ``?fields=`` only some top-level keys), written as its stats file at exit (with
``peak_rss_mb``; the launcher merges a tier's files over its restarts) and rewritten as its health file
(with ``pid`` and ``started_at``). Its readers parse it here rather than pick keys out of a dict, so a
renamed or retyped counter fails in one place.

Every model allows unknown keys (a daemon of another version may report more) and gives every top-level
field a default (a ``?fields=`` reply carries only what was asked; ``model_fields_set`` says what was).
Records inside (a round, an update) are whole: their fields are required where the daemon always writes
them.
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict

from common import keys


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow")


# ------------------------------------------------------------------ the daemons' stats
class DaemonStats(_Open):
    """What every role reports; also the model of stats whose role this version does not know."""

    #: counters a restarted daemon counts again from 0: a run's total is the sum over its processes
    per_process_counters: ClassVar[tuple[str, ...]] = ()
    #: lists of records each process keeps of its own work: a run's are all of them, oldest first
    record_lists: ClassVar[tuple[str, ...]] = ()

    role: str | None = None
    rejected: dict[str, int] = {}  # "kind:reason" → messages refused
    peak_rss_mb: float | None = None  # the stats file only: the process's peak resident memory


class RoundRecord(_Open):
    """One aggregated round as the aggregator records it. A round known only from its checkpoint (the
    record was lost with a killed aggregator) has ``round`` and ``seen_by`` alone."""

    round: int
    version: int | None = None
    updates: int | None = None
    intersections: list[str] = []
    gammas: list[float] = []
    train_loss: dict[str, float] = {}  # intersection → the loss its update reported
    update_norms: dict[str, float] = {}
    clipped: list[str] = []
    started_at: float | None = None
    seconds: float | None = None
    refused_updates: int | None = None
    seen_by: str | None = None  # "checkpoint" for a stub the launcher adds


class AggregatorStats(DaemonStats):
    record_lists: ClassVar[tuple[str, ...]] = ("rounds",)

    role: Literal["aggregator"] = keys.ROLE_CA
    strategy: str | None = None
    next_round: int = 0
    version: int = 0
    resumed_from: int | None = None  # the round of the checkpoint it started from
    run_id: str | None = None
    rounds: list[RoundRecord] = []


class UpdateRecord(_Open):
    """One LocalUpdate a trainer sent."""

    round: int
    train_loss: float
    samples: int
    steps: int
    train_steps_total: int
    bytes: int


class TrainerStats(DaemonStats):
    per_process_counters: ClassVar[tuple[str, ...]] = ("received", "bytes_received", "forfeited_steps")
    record_lists: ClassVar[tuple[str, ...]] = ("updates",)

    role: Literal["trainer"] = keys.ROLE_ET
    intersection: str | None = None
    density: float | None = None
    received: int = 0
    bytes_received: int = 0
    stored: int = 0  # rows in the store when the daemon stopped (the store outlives restarts: not summed)
    store_rows: int = 0  # rows now
    store_bytes: int = 0
    train_steps: int = 0  # kept in the store's meta across restarts: not summed
    forfeited_steps: int = 0
    model_version: int = 0
    global_version: int = 0
    last_round: int = -1
    updates: list[UpdateRecord] = []
    vehicle_counts: dict[str, int] = {}  # the interactor's generated / uploaded, from its clock
    run_id: str | None = None
    in_run: bool = False
    cloud_reachable: bool = False
    cut_off_sim_s: float = 0.0
    updates_resent: int = 0
    quarantined: dict[str, int] = {}  # reason → store rows moved aside


class ShieldCounts(_Open):
    """Mode dagger's shield: vehicle steps the model drove, all vehicle steps, and the rule's take-overs."""

    model_driven_steps: int = 0
    vehicle_steps: int = 0
    take_overs: int = 0


class VehicleStats(DaemonStats):
    per_process_counters: ClassVar[tuple[str, ...]] = ("generated", "uploaded", "discarded", "bytes_sent")
    record_lists: ClassVar[tuple[str, ...]] = ("episodes",)

    role: Literal["vehicle"] = keys.ROLE_VI
    intersection: str | None = None
    density: float | None = None
    sim_clock: float = 0.0
    model_version: int = 0
    global_version: int = 0
    model_source: str | None = None  # "edge", "global" or "file"; None: the rule drives
    mode: str | None = None
    shield: ShieldCounts = ShieldCounts()
    generated: int = 0
    uploaded: int = 0
    discarded: int = 0
    bytes_sent: int = 0
    per_vehicle: dict[str, dict[str, int]] = {}
    episodes: list[dict[str, Any]] = []  # EdgeMetrics of the newest episodes (common.messages has their schema)
    run_id: str | None = None
    snapshots_sent: int = 0


STATS_BY_ROLE: dict[str, type[DaemonStats]] = {keys.ROLE_CA: AggregatorStats, keys.ROLE_ET: TrainerStats, keys.ROLE_VI: VehicleStats}


def parse_stats(obj: object) -> DaemonStats:
    """A daemon's stats (the JSON object it reported) as its role's model; ValueError if they do not fit it."""
    if not isinstance(obj, dict):
        raise ValueError(f"stats are a JSON object, not {type(obj).__name__}")
    return STATS_BY_ROLE.get(obj.get("role"), DaemonStats).model_validate(obj)


# ------------------------------------------------------------------ the `ducf up` summary
class Traffic(_Open):
    messages: int = 0
    bytes: int = 0


class TierReport(_Open):
    """One tier's processes: restarts, the exit codes before the current one (negative: a signal), the
    last one's, and how many wrote no stats file (killed)."""

    restarts: int = 0
    exits: list[int] = []
    final: int | None = None
    stats_missing: int = 0
    peak_rss_mb: float | None = None


class DrivingRound(_Open):
    """The episodes of one intersection during one round, from the metrics its interactor published."""

    round: int
    episodes: int
    vehicles: int
    collided: int
    mean_velocity: float
    discomfort_per_step: float
    discomfort_sum: float


class IntersectionSummary(_Open):
    density: float
    driving: list[DrivingRound] = []
    train_loss: list[tuple[int, float]] = []  # (round, loss)
    generated: int = 0
    uploaded: int = 0
    discarded: int = 0
    communication_saving: float = 0.0  # the share of generated experience never uploaded
    received_by_trainer: int = 0
    stored: int = 0
    train_steps: int = 0
    bytes_sent_by_vehicles: int = 0
    global_version: int = 0  # the global model the vehicles drove last
    shield: ShieldCounts = ShieldCounts()


class RouterReport(_Open):
    endpoint: str
    watch: str  # the key expressions its watcher subscribed to, separated by spaces
    links: dict[str, Traffic] = {}


class SiteLink(_Open):
    """An edge-cloud site's TCP link to the cloud router, beside what the watchers saw at either end."""

    site_to_cloud_bytes: int = 0
    cloud_to_site_bytes: int = 0
    connections: int = 0
    refused_connections: int = 0
    experience_bytes_at_edge: int = 0
    update_bytes_at_cloud: int = 0
    site_to_cloud_per_experience_byte: float | None = None


class UpSummary(_Open):
    """What `ducf up` writes as ``summary.json`` and prints. ``edge_cloud`` comes with the edge-cloud
    topology, ``global_model`` once a round was aggregated, ``evaluation`` when the final model was
    evaluated; dump with ``exclude_unset`` so that a summary holds only what its run had."""

    model_config = ConfigDict(extra="allow", validate_assignment=True)  # the launcher sets those three as it goes

    endpoint: str | None = None
    wall_s: float = 0.0
    exit_codes: dict[str, int | None] = {}
    rounds_completed: int = 0
    rounds: list[RoundRecord] = []
    tiers: dict[str, TierReport] = {}
    gave_up: str | None = None  # the tier that used up its restarts
    refusals: dict[str, dict[str, int]] = {}  # tier (and "watcher") → "kind:reason" → count
    strategy: str | None = None
    discard_factor: float | None = None
    topology: str | None = None
    links: dict[str, Traffic] = {}
    routers: dict[str, RouterReport] = {}
    by_kind: dict[str, Traffic] = {}
    global_model_messages: int = 0
    intersections: dict[str, IntersectionSummary] = {}
    edge_cloud: dict[str, SiteLink] = {}
    global_model: str | None = None  # the model file written from the newest checkpoint
    evaluation: list[dict[str, Any]] = []  # rows of vehicle_interactor.evaluate

    def to_json(self) -> dict:
        """The summary as summary.json holds it (and `run_up` returns it)."""
        return self.model_dump(mode="json", exclude_unset=True)
