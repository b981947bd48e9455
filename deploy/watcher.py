"""The traffic watcher of `ducf up`: what each router session sees, counted per link and kept within bounds.

`classify` is the one map from a key expression to its tier-to-tier link; `TrafficWatcher` is a
subscriber callback on a router session that counts every sample per link, kind, intersection and
router, and keeps the newest plausible global models, metrics and (in tests) updates and round starts
of this run — decoded, validated and bounded, since any peer can publish on `ducf/**`.
"""

from __future__ import annotations

import logging
import threading
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from cloud_aggregator import read_run_id
from common import keys
from common.codec import RejectCounter, check_shapes, wire_to_arrays
from common.messages import EdgeMetrics, GlobalModel, LocalUpdate, RoundStart
from common.validation import Bounds, edge_metrics_problem, weights_problem

log = logging.getLogger("ducf.up")
MAX_METRICS_BYTES = 4096  # an EdgeMetrics message is a few hundred bytes


#: the link each edge key travels on (common/keys.py parses the key)
EDGE_LINKS = {"experience": "VI->ET", "clock": "VI->ET", "experience_batch": "VI->ET",
              "model": "ET->VI", "threshold": "ET->VI", "metrics": "VI->monitor"}


def classify(key: str) -> tuple[str, str, str | None] | None:
    """(link, kind, intersection) of a key: the tier-to-tier link it travels on, its kind (an edge key's
    leaf, a cloud key's name) and the intersection it names (None for the round and the global model);
    None for a key on no link. The one place that maps keys to links."""
    try:
        x, leaf = keys.parse_edge_key(key)
    except ValueError:
        pass
    else:
        return EDGE_LINKS[leaf], leaf, x
    try:
        return "ET->CA", "update", keys.parse_cloud_update_key(key)
    except ValueError:
        pass
    try:
        return "VI->viewer", "snapshot", keys.parse_snapshot_key(key)
    except ValueError:
        pass
    if key == keys.CLOUD_ROUND:
        return "CA->ET", "round", None
    if key == keys.cloud_model():
        return "CA->ET", "model", None
    return None


class Recent(list):
    """A list that keeps only its newest ``maxlen`` items: ``append`` drops the oldest; ``dropped`` counts them."""

    def __init__(self, maxlen: int) -> None:
        super().__init__()
        self.maxlen, self.dropped = maxlen, 0

    def append(self, item) -> None:
        super().append(item)
        if len(self) > self.maxlen:
            del self[0]
            self.dropped += 1


@dataclass
class TrafficWatcher:
    """Counts every sample it is given (the launcher's routers: `ducf/edge/**`, `ducf/cloud/**`) per link and per
    key kind; keeps metrics and model messages.

    Whatever peers publish (a hostile client may put any number of valid-looking messages on `ducf/**`),
    what it keeps is bounded:

    * ``messages``, ``bytes``, ``by_kind``: counters keyed by link and key kind, both from fixed sets
      (`classify`), so a handful of entries; ``per_router`` the same per router (samples that came
      through `on(router)`: the routers of the run) and per intersection, only the run's (``intersections``).
    * ``global_models``: the newest model per round, one per distinct round (the aggregator republishes
      its checkpointed model after a resume: that replaces, it does not add); ``global_model_messages``
      counts them all. With ``rounds`` set (`run_up` sets federation.rounds) only rounds 0 … rounds−1
      are accepted; in any case at most ``max_rounds`` distinct rounds, the lowest dropped first.
    * ``episodes``: the newest ``max_episodes`` (round, EdgeMetrics) pairs; older ones are only counted
      (``episodes.dropped``).
    * ``updates``, ``round_starts`` (with ``keep_payloads`` only): the newest ``max_payloads`` each, in
      arrival order (``.dropped`` counts the rest).
    * every decoded payload is at most ``max_payload_bytes`` (metrics: ``MAX_METRICS_BYTES``); with
      ``shapes`` set (`run_up` sets the policy's) models and updates of other shapes are refused; with
      ``intersections`` set, metrics and updates of other intersections are refused, as are those whose
      key names another intersection than the message.

    Worst case, without ``shapes``: (max_rounds + 2·max_payloads) × max_payload_bytes plus
    max_episodes × MAX_METRICS_BYTES. Everything refused is counted in ``rejects`` (`kind:reason` →
    count), which the summary lists under ``refusals["watcher"]``.
    """

    keep_payloads: bool = False
    rounds: int | None = None
    bounds: Bounds | None = None  # with it, models and metrics must pass common.validation
    checkpoint_dir: Path | None = None  # the aggregator's: with it, models, updates and rounds must carry its run id
    intersections: frozenset[str] | None = None
    shapes: dict | None = None
    max_rounds: int = 64
    max_episodes: int = 10_000
    max_payloads: int = 512
    max_payload_bytes: int = 1 << 20
    messages: dict = field(default_factory=lambda: defaultdict(int))
    bytes: dict = field(default_factory=lambda: defaultdict(int))
    by_kind: dict = field(default_factory=lambda: defaultdict(lambda: [0, 0]))
    # router → (link, intersection or None) → [messages, bytes]: what each router's watcher saw (`on`)
    per_router: dict = field(default_factory=lambda: defaultdict(lambda: defaultdict(lambda: [0, 0])))
    global_model_messages: int = 0
    rejects: RejectCounter = field(default_factory=lambda: RejectCounter(log))
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.episodes = Recent(self.max_episodes)
        self.updates = Recent(self.max_payloads)
        self.round_starts = Recent(self.max_payloads)
        self._models: dict[int, GlobalModel] = {}  # round → the newest GlobalModel of that round
        self._known_run_id: str | None = None

    def limit(self, rounds: int, intersections, shapes: dict | None = None, bounds: Bounds | None = None,
              checkpoint_dir: Path | None = None) -> TrafficWatcher:
        """Accept only this run's rounds, intersections, weight shapes, plausible values and aggregator run
        (what is already set stays)."""
        self.rounds = self.rounds if self.rounds is not None else rounds
        self.intersections = self.intersections if self.intersections is not None else frozenset(intersections)
        self.shapes = self.shapes if self.shapes is not None else shapes
        self.bounds = self.bounds if self.bounds is not None else bounds
        self.checkpoint_dir = self.checkpoint_dir if self.checkpoint_dir is not None else checkpoint_dir
        return self

    def _run_id(self) -> str | None:
        """The aggregator's run id, read from its checkpoint directory until found (it is written before any round)."""
        if self._known_run_id is None and self.checkpoint_dir is not None:
            self._known_run_id = read_run_id(self.checkpoint_dir)
        return self._known_run_id

    def on(self, router: str):
        """The subscriber callback for the watcher on `router`: the same as calling the watcher, and the
        sample is also counted under that router (`router_links`)."""
        return lambda sample: self(sample, router)

    def __call__(self, sample: zenoh.Sample, router: str | None = None) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        route = classify(key)
        if route is None:
            return
        link, kind, x = route
        with self.lock:
            self.messages[link] += 1
            self.bytes[link] += len(payload)
            self.by_kind[kind][0] += 1
            self.by_kind[kind][1] += len(payload)
            if router is not None:  # a key's intersection only when it is one of the run's (bounded)
                counts = self.per_router[router][link, x if self.intersections is not None and x in self.intersections else None]
                counts[0] += 1
                counts[1] += len(payload)
        if kind == "metrics":
            msg = self.rejects.decode(payload, EdgeMetrics, "metrics", max_bytes=MAX_METRICS_BYTES)
            problem = None if msg is None or self.bounds is None else edge_metrics_problem(self.bounds, msg)
            if problem is not None:
                self.rejects.refuse("metrics", problem)
            elif msg is not None and self._from(msg, "metrics", x):
                with self.lock:
                    self.episodes.append((self._current_round(), msg))
        elif key == keys.cloud_model():
            msg = self._decode_model(payload, GlobalModel, "global_model")
            if msg is not None:
                with self.lock:
                    self.global_model_messages += 1
                    self._models[msg.round] = msg
                    if len(self._models) > self.max_rounds:
                        del self._models[min(self._models)]
        elif link == "ET->CA" and self.keep_payloads:
            msg = self._decode_model(payload, LocalUpdate, "local_update")
            if msg is not None and self._from(msg, "local_update", x):
                with self.lock:
                    self.updates.append(msg)
        elif key == keys.CLOUD_ROUND and self.keep_payloads:
            msg = self._decode_model(payload, RoundStart, "round_start")
            if msg is not None:
                with self.lock:
                    self.round_starts.append(msg)

    def _from(self, msg, kind: str, key_intersection: str) -> bool:
        """Whether `msg` is one of this run's intersections and its key names the same one."""
        if msg.intersection != key_intersection:
            self.rejects.refuse(kind, "key_mismatch")
        elif self.intersections is not None and msg.intersection not in self.intersections:
            self.rejects.refuse(kind, "unknown_intersection")
        else:
            return True
        return False

    def _decode_model(self, payload: bytes, cls, kind: str):
        """A GlobalModel, LocalUpdate or RoundStart of this run's rounds and shapes, or None (counted)."""
        msg = self.rejects.decode(payload, cls, kind, max_bytes=self.max_payload_bytes)
        if msg is None:
            return None
        if self.rounds is not None and msg.round >= self.rounds:
            self.rejects.refuse(kind, "round_out_of_range")
            return None
        if self.shapes is not None:
            try:
                check_shapes({n: t.shape for n, t in msg.weights.tensors.items()}, self.shapes)
            except ValueError:
                self.rejects.refuse(kind, "wrong_shape")
                return None
        if self.bounds is not None and weights_problem(self.bounds, wire_to_arrays(msg.weights)):
            self.rejects.refuse(kind, "weights_out_of_range")
            return None
        if self.checkpoint_dir is not None and msg.run_id != self._run_id():
            self.rejects.refuse(kind, "other_run")
            return None
        return msg

    @property
    def global_models(self) -> list[GlobalModel]:
        """The newest global model of each distinct round, by round (so the last is the final model)."""
        with self.lock:
            return [self._models[r] for r in sorted(self._models)]

    def rounds_seen(self) -> list[int]:
        """The distinct rounds a global model was seen for."""
        with self.lock:
            return sorted(self._models)

    def current_round(self) -> int:
        with self.lock:
            return self._current_round()

    def _current_round(self) -> int:
        return max(self._models) + 1 if self._models else 0

    def links(self) -> dict:
        with self.lock:
            return {link: {"messages": self.messages[link], "bytes": self.bytes[link]} for link in sorted(self.messages)}

    def router_links(self) -> dict[str, dict]:
        """router → link → {messages, bytes}: what the watcher on each router saw."""
        with self.lock:
            out = {}
            for router, counts in sorted(self.per_router.items()):
                links: dict = defaultdict(lambda: {"messages": 0, "bytes": 0})
                for (link, _), (n, b) in counts.items():
                    links[link]["messages"] += n
                    links[link]["bytes"] += b
                out[router] = dict(sorted(links.items()))
            return out

    def bytes_by_intersection(self, router: str, link: str) -> dict[str, int]:
        """Intersection → bytes of `link` the watcher on `router` saw from keys naming it."""
        with self.lock:
            return {x: b for (lk, x), (_, b) in self.per_router.get(router, {}).items() if lk == link and x is not None}

    def refusals(self) -> dict[str, int]:
        """The watcher's own refusals (`kind:reason` → count), with what its bounds dropped."""
        out = self.rejects.snapshot()
        with self.lock:
            for name, kept in (("episodes", self.episodes), ("updates", self.updates), ("round_starts", self.round_starts)):
                if kept.dropped:
                    out[f"{name}:over_bound"] = kept.dropped
        return dict(sorted(out.items()))
