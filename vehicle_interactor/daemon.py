"""The vehicle interactor daemon: one intersection's world, every vehicle an interactor on the wire.

Each step every controlled vehicle produces an experience (s, a_rule). With a model it also computes
the loss (π(s) − a_rule)² and uploads the experience under its own key only when the loss exceeds the
trainer's threshold Th (loss-aware selection, paper Section IV); with no model or no Th yet, it uploads
everything. It fetches the newest model and Th at start (get on the trainer's queryable), then follows
their updates. To keep gradient steps per simulated second fixed, it does not run more than
``learning.max_lead_s`` simulated seconds ahead of what its trainer has trained on.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import zenoh

from common import keys
from common.codec import RejectCounter, encode
from common.config import DUCFConfig
from common.messages import Clock, EdgeMetrics, EdgeModel, Experience, Threshold
from common.policy import NumpyPolicy
from common.runtime import StopFlag, event
from common.zenoh_session import get_latest
from vehicle_interactor.world import World

log = logging.getLogger("ducf.vehicle")
CLOCK_EVERY_STEPS = 5  # publish the simulated clock twice a simulated second


@dataclass
class UploadCounters:
    """Experiences generated / uploaded / discarded and bytes sent, per vehicle and in total."""

    generated: Counter = field(default_factory=Counter)
    uploaded: Counter = field(default_factory=Counter)
    bytes_sent: Counter = field(default_factory=Counter)

    def totals(self) -> dict[str, int]:
        gen, up = sum(self.generated.values()), sum(self.uploaded.values())
        return {"generated": gen, "uploaded": up, "discarded": gen - up, "bytes_sent": sum(self.bytes_sent.values())}

    def per_vehicle(self) -> dict[str, dict[str, int]]:
        return {
            v: {"generated": g, "uploaded": self.uploaded[v], "discarded": g - self.uploaded[v], "bytes_sent": self.bytes_sent[v]}
            for v, g in self.generated.items()
        }


def select_for_upload(losses: np.ndarray | None, threshold: float | None) -> np.ndarray | None:
    """Loss-aware selection (Section IV): upload where loss > Th; None means upload everything."""
    if losses is None or threshold is None:
        return None
    return losses > threshold


class VehicleInteractor:
    def __init__(self, cfg: DUCFConfig, session: zenoh.Session, intersection: str, density: float, stop: StopFlag):
        self.cfg, self.session, self.x, self.density, self.stop = cfg, session, keys.check_id(intersection), density, stop
        self.rejects = RejectCounter(log)
        self.counters = UploadCounters()
        self.policy: NumpyPolicy | None = None
        self.model_version = 0
        self.threshold: float | None = None
        self.trained_sim_time = 0.0
        self.trainer_seen = False
        self.sim_clock = 0.0  # simulated seconds over all episodes: the experience clock the trainer paces on
        self.step_count = 0
        self.episodes_done: list[dict] = []
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ inputs from the trainer
    def on_model(self, payload) -> None:
        msg = self.rejects.decode(payload, EdgeModel, "edge_model")
        if msg is None or msg.intersection != self.x:
            return
        try:
            policy = NumpyPolicy(msg.weights, hidden=self.cfg.learning.hidden)
        except Exception as exc:  # wrong shapes: count and keep the current model
            self.rejects.counts["edge_model"] += 1
            event(log, "model_rejected", logging.WARNING, reason=str(exc))
            return
        with self._lock:
            if msg.version >= self.model_version:
                self.policy, self.model_version = policy, msg.version
        event(log, "model_received", version=msg.version)

    def on_threshold(self, payload) -> None:
        msg = self.rejects.decode(payload, Threshold, "threshold")
        if msg is None or msg.intersection != self.x:
            return
        with self._lock:
            self.threshold = msg.threshold
            self.trained_sim_time = max(self.trained_sim_time, msg.trained_sim_time)
            self.trainer_seen = True

    # ------------------------------------------------------------------ the loop
    def run(self) -> None:
        s, x = self.session, self.x
        subs = [
            s.declare_subscriber(keys.edge_model(x), lambda smp: self.on_model(smp.payload.to_bytes())),
            s.declare_subscriber(keys.edge_threshold(x), lambda smp: self.on_threshold(smp.payload.to_bytes())),
        ]
        token = s.liveliness().declare_token(keys.alive(keys.ROLE_VI, x))
        for key, handle in ((keys.edge_model(x), self.on_model), (keys.edge_threshold(x), self.on_threshold)):
            payload = get_latest(s, key, timeout_s=2.0)  # the newest model and Th, if a trainer is up
            if payload is not None:
                handle(payload)
        event(log, "vehicle_started", intersection=x, density=self.density, model_version=self.model_version)
        vc = self.cfg.vehicle
        episode = 0
        try:
            while not self.stop and (vc.episodes == 0 or episode < vc.episodes):
                self.run_episode(episode)
                episode += 1
        finally:
            token.undeclare()
            for sub in subs:
                sub.undeclare()

    def run_episode(self, episode: int) -> None:
        vc, dt = self.cfg.vehicle, self.cfg.world.dt
        world = World(self.cfg, [self.density], seed=[vc.seed * 100_003 + episode])
        start = time.monotonic()
        steps = int(round(self.cfg.episode_seconds / dt))
        for i in range(steps):
            if not self.wait_for_trainer():
                event(log, "episode_cut", episode=episode, sim_time=round(world.time, 2))
                return  # a cut-short episode has no comparable metrics
            with self._lock:
                policy, version, threshold = self.policy, self.model_version, self.threshold
            # a model mode drives by the rule until the first model has arrived
            mode = vc.mode if policy is not None else "rule"
            exp = world.step(mode, policy if mode != "rule" else None, want_experience=True)
            if exp is not None and exp.state.shape[0]:
                self.upload(exp, episode, policy, version, threshold)
            self.sim_clock += dt
            self.step_count += 1
            if self.step_count % CLOCK_EVERY_STEPS == 0:
                self.publish_clock()
            if vc.realtime:
                lag = start + (i + 1) * dt - time.monotonic()
                if lag > 0:
                    self.stop.wait(lag)
        self.publish_clock()
        self.publish_metrics(episode, world)

    def publish_clock(self) -> None:
        totals = self.counters.totals()
        msg = Clock(intersection=self.x, sim_time=self.sim_clock, generated=totals["generated"], uploaded=totals["uploaded"])
        self.session.put(keys.edge_clock(self.x), encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)

    def wait_for_trainer(self) -> bool:
        """Flow control: hold until the trainer has announced itself, and while more than max_lead_s ahead
        of it; False when stopping. max_lead_s = 0 runs free (and uploads even with no trainer listening)."""
        lead = self.cfg.learning.max_lead_s
        if lead <= 0:
            return not self.stop
        waited = 0
        # before the first threshold our trainer may not be subscribed yet: what we sent would be lost
        while not self.trainer_seen or self.sim_clock > self.trained_sim_time + lead:
            if waited % 100 == 0:  # every 0.5 s: re-announce our clock (a trainer that joined late missed it)
                self.publish_clock()
                if waited:
                    event(log, "waiting_for_trainer", logging.DEBUG, sim_clock=round(self.sim_clock, 2), trained=round(self.trained_sim_time, 2))
            waited += 1
            if self.stop.wait(0.005):
                return False
        return not self.stop

    def upload(self, exp, episode: int, policy: NumpyPolicy | None, version: int, threshold: float | None) -> None:
        losses = None
        if policy is not None:  # the loss (π(s) − a_rule)² of Section IV; a model mode already ran π(s)
            predicted = exp.model_action if exp.model_action is not None else policy(exp.state)
            losses = (np.asarray(predicted, dtype=np.float64) - exp.rule_action) ** 2
        chosen = select_for_upload(losses, threshold)
        for j in range(exp.state.shape[0]):
            vid = f"e{episode}v{exp.vehicle_id[j]}"
            self.counters.generated[vid] += 1
            if chosen is not None and not chosen[j]:
                continue
            msg = Experience(
                intersection=self.x,
                vehicle_id=vid,
                state=exp.state[j],
                rule_action=float(exp.rule_action[j]),
                model_version=version,
                sim_time=self.sim_clock,
                loss=None if losses is None else float(losses[j]),
            )
            payload = encode(msg)
            self.session.put(keys.experience(self.x, vid), payload, congestion_control=zenoh.CongestionControl.BLOCK)
            self.counters.uploaded[vid] += 1
            self.counters.bytes_sent[vid] += len(payload)

    def publish_metrics(self, episode: int, world: World) -> None:
        m = world.metrics()[0]
        totals = self.counters.totals()
        msg = EdgeMetrics(
            intersection=self.x,
            episode=episode,
            sim_time=self.sim_clock,
            model_version=self.model_version,
            **{k: m[k] for k in ("vehicles", "collided", "collision_ratio", "mean_velocity", "discomfort_sum", "discomfort_per_step", "waiting")},
            **totals,
        )
        self.session.put(keys.edge_metrics(self.x), encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)
        record = msg.model_dump(exclude={"schema_version", "kind"})
        self.episodes_done.append(record)
        event(log, "episode_done", **record)

    def stats(self) -> dict:
        return {
            "role": keys.ROLE_VI,
            "intersection": self.x,
            "density": self.density,
            "sim_clock": self.sim_clock,
            "model_version": self.model_version,
            **self.counters.totals(),
            "per_vehicle": self.counters.per_vehicle(),
            "episodes": self.episodes_done,
            "rejected": dict(self.rejects.counts),
        }
