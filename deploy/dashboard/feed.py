"""What the dashboard knows: a Zenoh client's view of one DUCF deployment, decoded, validated and bounded.

The feed joins a router like any other client and subscribes only to light, low-rate keys
(docs/DESIGN-CHOICES.md, "Dashboard"):

* ``ducf/view/*/snapshot`` — the vehicles of each intersection (published only while someone, i.e. this
  feed, subscribes: the vehicle interactor asks Zenoh's matching status);
* ``ducf/edge/*/clock``, ``/threshold``, ``/metrics`` — each interactor's counters (generated / uploaded:
  the share of experience discarded, live), each trainer's threshold and model version, per-episode
  collisions; clocks and thresholds come hundreds a second from a fast interactor, so all are counted
  but at most ``decode_hz`` a second per intersection are decoded;
* ``ducf/cloud/**`` — round starts (round, deadline), updates (who has sent, training loss), global
  models (the version on the road): a handful of messages a round;
* ``ducf/alive/**`` (liveliness) — who is up, and restarts (a token that comes back);
* gets on ``ducf/stats/**?fields=…`` every few seconds — refusals per kind and reason of each daemon.

It never subscribes to experience unless told to (``watch_experience``, what `ducf up --dashboard`
does on its single embedded router): on a site router of an edge-cloud deployment a subscription to
``ducf/edge/*/vehicle/*/experience`` from the cloud side would pull every vehicle's experience across
the site's uplink, the traffic DUCF exists to save. Without it the VI→ET row shows the interactors' own
counters (from their clocks). Edge models (25 kB each) are never subscribed: their versions travel in
the thresholds.

Everything kept is bounded whatever peers publish: at most ``max_intersections`` intersections and
``max_nodes`` nodes (more are refused and counted), the newest ``max_rounds`` rounds of losses, the
newest ``max_episodes`` episodes per intersection, and refusal counters keyed by fixed codes.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import OrderedDict, defaultdict, deque

from common import keys
from common.bus import Bus, Message, payload_bytes
from common.codec import RejectCounter
from common.config import DUCFConfig
from common.messages import EXPERIENCE_RECORD, SNAPSHOT_DRIVERS, Clock, EdgeMetrics, GlobalModel, LocalUpdate, RoundStart, Snapshot, Threshold
from common.stats import parse_stats
from common.validation import Bounds, clock_problem, edge_metrics_problem, snapshot_problem, threshold_problem
from common.wire_limits import limits_from_config
from deploy.watcher import classify

log = logging.getLogger("ducf.dashboard")
STATS_FIELDS = "role,intersection,rejected,model_version,global_version,version,next_round"
_LIGHT_KEYS = ("ducf/view/*/snapshot", "ducf/edge/*/clock", "ducf/edge/*/threshold", "ducf/edge/*/metrics", "ducf/cloud/**")
_EXPERIENCE_KEYS = ("ducf/edge/*/vehicle/*/experience", "ducf/edge/*/experience_batch")


class Feed:
    """The dashboard's state, fed by Zenoh callbacks; `state()` is the JSON the page draws."""

    def __init__(self, cfg: DUCFConfig, watch_experience: bool = False, max_intersections: int = 64, max_nodes: int = 1024,
                 max_rounds: int = 200, max_episodes: int = 50, decode_hz: float = 5.0) -> None:
        self.cfg, self.watch_experience, self.decode_hz = cfg, watch_experience, decode_hz
        self._decoded_at: dict[tuple[str, str | None], float] = {}
        self.bounds = Bounds.from_config(cfg)
        self.rejects = RejectCounter(log, limits_from_config(cfg))
        self.max_intersections, self.max_nodes, self.max_rounds, self.max_episodes = max_intersections, max_nodes, max_rounds, max_episodes
        self.lock = threading.Lock()
        self.started = time.time()
        self.links: dict = defaultdict(lambda: [0, 0])  # link → [messages, bytes] this feed received
        self.by_kind: dict = defaultdict(lambda: [0, 0])  # (link, kind) → [messages, bytes]
        self.intersections: dict[str, dict] = {}
        self.rounds: OrderedDict[int, dict] = OrderedDict()  # round → {"started", "deadline_s", "updates": {x: loss}}
        self.run_id: str | None = None
        self.strategy: str | None = None
        self.global_version: int | None = None
        self.global_round: int | None = None
        self.nodes: dict[tuple[str, str], dict] = {}
        self.daemon_refusals: dict[str, dict[str, int]] = {}
        self.snapshots = 0
        self.version = 0  # bumped on every change the page should see
        self._handles: list = []
        self.bus: Bus | None = None
        # what each kind of message does to the page's state (the router classifies the key, deploy/watcher.py)
        self._handlers = {"snapshot": self._snapshot, "clock": self._clock, "threshold": self._threshold,
                          "metrics": self._metrics, "round": self._round, "update": self._update}
        self._global_key = keys.cloud_model()

    # ------------------------------------------------------------------ wiring
    def attach(self, bus: Bus) -> None:
        """Declare the subscriptions on `bus` (see the module docstring for which and why)."""
        self.bus = bus
        for key in _LIGHT_KEYS + (_EXPERIENCE_KEYS if self.watch_experience else ()):
            self._handles.append(bus.subscribe(key, self.on_sample))
        self._handles.append(bus.watch(keys.ALIVE_ALL, self.on_alive))

    def detach(self) -> None:
        for handle in self._handles:
            handle.undeclare()
        self._handles.clear()

    def poll_stats(self, timeout_s: float = 1.0) -> None:
        """Ask every daemon for its refusals (and versions), only the fields the page shows."""
        if self.bus is None:
            return
        found: dict[str, dict[str, int]] = {}
        for reply in self.bus.get(f"{keys.STATS_ALL}?fields={STATS_FIELDS}", timeout_s):
            if len(reply.payload) > 1 << 16:
                continue
            try:
                role, node = reply.key.split("/")[2:4]
                keys.check_id(role), keys.check_id(node)
                refused = {k[:80]: n for k, n in parse_stats(json.loads(payload_bytes(reply.payload))).rejected.items()}
            except ValueError:  # not JSON, or not a daemon's stats
                self.rejects.refuse("stats", "bad_reply")
                continue
            if len(found) < self.max_nodes:
                found[f"{role}/{node}"] = dict(sorted(refused.items())[:64])
        with self.lock:
            self.daemon_refusals = found
            self.version += 1

    # ------------------------------------------------------------------ callbacks (the bus's threads)
    def on_sample(self, sample: Message) -> None:
        key = sample.key
        route = classify(key)
        if route is None:
            return
        link, kind, x = route
        size = len(sample.payload)
        with self.lock:
            self.links[link][0] += 1
            self.links[link][1] += size
            self.by_kind[link, kind][0] += 1
            self.by_kind[link, kind][1] += size
        if kind in ("experience", "experience_batch", "model") and x is not None:
            return  # counted only
        if kind in ("clock", "threshold") and not self._due(kind, x):
            return  # counted; a page needs a few of these a second, an interactor sends hundreds
        handler = self._global if key == self._global_key else self._handlers.get(kind)
        if handler is not None:
            handler(sample.payload, x)

    def _due(self, kind: str, x: str | None) -> bool:
        """Whether a `kind` message of `x` is to be decoded now: at most `decode_hz` a second per kind and
        intersection (an unchecked key's intersection is only a dict key here, bounded below)."""
        now = time.monotonic()
        with self.lock:
            last = self._decoded_at.get((kind, x))
            if last is not None and now - last < 1.0 / self.decode_hz:
                return False
            if last is not None or len(self._decoded_at) < 4 * self.max_intersections:
                self._decoded_at[kind, x] = now
            return True

    def _slot(self, x: str | None, kind: str) -> dict | None:
        """The record of intersection `x` (made on first sight, up to `max_intersections`); call under the lock."""
        if x is None:
            return None
        slot = self.intersections.get(x)
        if slot is None:
            if len(self.intersections) >= self.max_intersections:
                self.rejects.refuse(kind, "too_many_intersections")
                return None
            slot = self.intersections[x] = {"snapshot": None, "clock": None, "threshold": None, "model_version": None,
                                            "episodes": deque(maxlen=self.max_episodes)}
        return slot

    def _decode(self, payload, cls, kind: str, x: str | None, problem=None):
        msg = self.rejects.decode(payload, cls, kind)
        if msg is None:
            return None
        if x is not None and getattr(msg, "intersection", x) != x:
            self.rejects.refuse(kind, "key_mismatch")
            return None
        reason = problem(self.bounds, msg) if problem is not None else None
        if reason is not None:
            self.rejects.refuse(kind, reason)
            return None
        return msg

    def _snapshot(self, payload, x: str) -> None:
        msg = self._decode(payload, Snapshot, "snapshot", x, snapshot_problem)
        if msg is None:
            return
        rows = msg.rows()
        view = {"sim_time": msg.sim_time, "episode": msg.episode, "lane_length": msg.lane_length,
                "conflict_offset": msg.conflict_offset, "model_version": msg.model_version, "global_version": msg.global_version,
                "collided_total": msg.collided_total, "received": time.time(),
                "vehicles": [[int(r["vehicle_id"]), int(r["lane"]), SNAPSHOT_DRIVERS[r["driver"]], bool(r["collided"]),
                              round(float(r["position"]), 2), round(float(r["velocity"]), 2)] for r in rows]}
        if self._keep(x, "snapshot", lambda slot: slot.update(snapshot=view)):
            with self.lock:
                self.snapshots += 1

    def _keep(self, x: str, kind: str, change, *, seen: bool = True) -> bool:
        """Apply ``change`` to intersection ``x``'s record under the lock (False: no room for ``x``); with
        ``seen``, the page is told the state changed."""
        with self.lock:
            slot = self._slot(x, kind)
            if slot is None:
                return False
            change(slot)
            if seen:
                self.version += 1
            return True

    def _clock(self, payload, x: str) -> None:
        msg = self._decode(payload, Clock, "clock", x, clock_problem)
        if msg is not None:
            self._keep(x, "clock", lambda slot: slot.update(clock={"sim_time": msg.sim_time, "generated": msg.generated,
                                                                   "uploaded": msg.uploaded}))

    def _threshold(self, payload, x: str) -> None:
        msg = self._decode(payload, Threshold, "threshold", x, threshold_problem)
        if msg is not None:  # shown with the next change: a threshold alone does not push the page
            self._keep(x, "threshold", lambda slot: slot.update(threshold=msg.threshold, model_version=msg.model_version), seen=False)

    def _metrics(self, payload, x: str) -> None:
        msg = self._decode(payload, EdgeMetrics, "metrics", x, edge_metrics_problem)
        if msg is not None:
            self._keep(x, "metrics", lambda slot: slot["episodes"].append({
                "episode": msg.episode, "vehicles": msg.vehicles, "collided": msg.collided,
                "mean_velocity": round(msg.mean_velocity, 3), "global_version": msg.global_version}))

    def _round_record(self, r: int) -> dict:
        """The record of round `r` (under the lock), keeping the newest `max_rounds`."""
        record = self.rounds.get(r)
        if record is None:
            record = self.rounds[r] = {"started": None, "deadline_s": None, "updates": {}}
            while len(self.rounds) > self.max_rounds:
                self.rounds.popitem(last=False)
        return record

    def _round(self, payload, _x) -> None:
        msg = self._decode(payload, RoundStart, "round_start", None)
        if msg is None:
            return
        if msg.deadline_s > self.bounds.max_deadline_s:
            return self.rejects.refuse("round_start", "deadline_out_of_range")
        with self.lock:
            if msg.run_id != self.run_id:  # a new aggregator run: its rounds start again
                self.run_id, self.rounds = msg.run_id, OrderedDict()
            self.strategy = msg.strategy
            record = self._round_record(msg.round)
            record["started"], record["deadline_s"] = time.time(), msg.deadline_s
            self.version += 1

    def _update(self, payload, x: str) -> None:
        msg = self._decode(payload, LocalUpdate, "local_update", x)
        if msg is None:
            return
        if msg.train_loss > self.bounds.max_loss:
            return self.rejects.refuse("local_update", "loss_out_of_range")
        with self.lock:
            if self.run_id is not None and msg.run_id != self.run_id:
                return self.rejects.refuse("local_update", "other_run")
            if msg.round not in self.rounds and len(self.rounds) and msg.round < min(self.rounds):
                return  # older than what is kept
            if len(self._round_record(msg.round)["updates"]) < self.max_intersections:
                self.rounds[msg.round]["updates"][x] = round(msg.train_loss, 6)
            self.version += 1

    def _global(self, payload, _x) -> None:
        msg = self._decode(payload, GlobalModel, "global_model", None)
        if msg is None:
            return
        if msg.version > msg.round + 1:
            return self.rejects.refuse("global_model", "version_ahead_of_round")
        with self.lock:
            if self.run_id is None or msg.run_id == self.run_id:
                self.global_version, self.global_round = msg.version, msg.round
                self.version += 1

    def on_alive(self, key: str, up: bool) -> None:
        try:
            role, node = keys.parse_alive_key(key)
        except ValueError:
            return self.rejects.refuse("liveliness", "bad_key")
        with self.lock:
            record = self.nodes.get((role, node))
            if record is None:
                if len(self.nodes) >= self.max_nodes:
                    return self.rejects.refuse("liveliness", "too_many_nodes")
                record = self.nodes[role, node] = {"alive": False, "restarts": 0, "since": time.time(), "seen": False}
            if up and not record["alive"]:
                if record["seen"]:
                    record["restarts"] += 1  # the token came back: the node was restarted (or reconnected)
                record["seen"], record["since"] = True, time.time()
            record["alive"] = up
            self.version += 1

    # ------------------------------------------------------------------ the page's view
    def state(self) -> dict:
        """Everything the page draws, as JSON-ready values."""
        with self.lock:
            rounds = list(self.rounds.items())
            current = rounds[-1] if rounds else None
            intersections = {}
            for x, slot in sorted(self.intersections.items()):
                clock = slot["clock"]
                discarded = None
                if clock and clock["generated"]:
                    discarded = 1.0 - clock["uploaded"] / clock["generated"]
                intersections[x] = {"snapshot": slot["snapshot"], "clock": clock, "discarded_share": discarded,
                                    "threshold": slot["threshold"], "model_version": slot["model_version"],
                                    "episodes": list(slot["episodes"])}
            experience = {x: {"messages": v["clock"]["uploaded"], "bytes": v["clock"]["uploaded"] * EXPERIENCE_RECORD.itemsize}
                          for x, v in intersections.items() if v["clock"]}
            live = [t for t in self.nodes.values() if t["alive"]]
            return {
                "version": self.version,
                "now": time.time(),
                "intersections": intersections,
                "federation": {
                    "run_id": self.run_id, "strategy": self.strategy,
                    "round": current[0] if current else None,
                    "round_started": current[1]["started"] if current else None,
                    "deadline_s": current[1]["deadline_s"] if current else None,
                    "updates_in": sorted(current[1]["updates"]) if current else [],
                    "trainers": sorted(n for (role, n), t in self.nodes.items() if role == keys.ROLE_ET and t["alive"]),
                    "losses": {r: rec["updates"] for r, rec in rounds if rec["updates"]},
                    "global_version": self.global_version, "global_round": self.global_round,
                },
                "traffic": {
                    "links": {link: {"messages": n, "bytes": b} for link, (n, b) in sorted(self.links.items())},
                    "by_kind": [{"link": link, "kind": kind, "messages": n, "bytes": b}
                                for (link, kind), (n, b) in sorted(self.by_kind.items())],
                    "watch_experience": self.watch_experience,
                    "experience_from_clocks": experience,
                    "refusals": {"dashboard": self.rejects.snapshot(), **self.daemon_refusals},
                },
                "nodes": [{"role": role, "id": node, "alive": t["alive"], "restarts": t["restarts"], "since": t["since"]}
                          for (role, node), t in sorted(self.nodes.items())],
                "live_nodes": len(live),
                "snapshots": self.snapshots,
            }
