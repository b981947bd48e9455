"""How far a vehicle interactor's clock may run ahead of its trainer: a pure core, no I/O.

The trainer takes a fixed number of gradient steps per simulated second of its vehicles' clock
(docs/DESIGN-CHOICES.md, "Learning and federation", Pacing), and every threshold message says how
much simulated time it has trained on. :class:`TrainerPacing` keeps that, the newest threshold Th
(Eq. 13, which the vehicles' loss-aware selection of Section IV compares losses with) and the
vehicle's own clock ``sim_clock``, and decides whether the world may take its next step:

* before the trainer's first threshold the vehicle holds (``no_trainer_yet``): the trainer declares
  its subscribers before it publishes one, so what is sent earlier may be lost (docs/DESIGN-CHOICES.md,
  "Wire and processes", Start-up);
* it holds while ``sim_clock`` is more than ``max_lead_s`` past the trained time (``ahead_of_trainer``);
* with ``max_lead_s`` = 0, or not learning (a deployment), it runs free.

A restarted vehicle resumes its clock once, at the first threshold, at the time its trainer has
trained on (:meth:`TrainerPacing.resume`). From then on a threshold that claims training on more
simulated time than the clock plus ``clock_slack_s`` is refused (``trained_time_ahead``,
docs/DESIGN-CHOICES.md, "Trust boundary"). So after the resume ``trained_sim_time ≤ sim_clock +
clock_slack_s``, both only grow, and a clock that steps only when :meth:`TrainerPacing.may_step` says
so stays within ``max_lead_s`` plus one step of the trained time (tests/unit/test_pacing.py).
"""

from __future__ import annotations

from vehicle_interactor.lineage import TAKEN, Decision, refused


class TrainerPacing:
    """Threshold, trained time and the vehicle clock, with the flow-control decision over them."""

    def __init__(self, max_lead_s: float, clock_slack_s: float, learn: bool = True) -> None:
        self.max_lead_s, self.clock_slack_s, self.learn = max_lead_s, clock_slack_s, learn
        self.threshold: float | None = None  # None: no Th yet, everything is uploaded
        self.trained_sim_time = 0.0
        self.trainer_seen = False  # a threshold has been taken
        self.resumed = False  # the clock has been set from the trainer's first threshold
        self.sim_clock = 0.0  # simulated seconds over all episodes: the experience clock the trainer paces on

    def offer_threshold(self, threshold: float, trained_sim_time: float) -> Decision:
        """A threshold message of our trainer, already validated (intersection, bounds)."""
        if self.resumed and trained_sim_time > self.sim_clock + self.clock_slack_s:
            return refused("trained_time_ahead")  # a trainer's steps stand for simulated time we sent it
        self.threshold = threshold
        self.trained_sim_time = max(self.trained_sim_time, trained_sim_time)
        self.trainer_seen = True
        return TAKEN

    def resume(self) -> float | None:
        """Once, after the first threshold: continue from the time the trainer has trained on (a restart).
        The clock it jumped from when it jumped, else None."""
        if self.resumed or not self.trainer_seen:
            return None
        self.resumed = True
        if self.trained_sim_time <= self.sim_clock:
            return None
        jumped_from, self.sim_clock = self.sim_clock, self.trained_sim_time
        return jumped_from

    def hold_reason(self) -> str | None:
        """Why the world must not step now, or None when it may."""
        if self.max_lead_s <= 0 or not self.learn:
            return None  # runs free (and uploads even with no trainer listening)
        if not self.trainer_seen:
            return "no_trainer_yet"
        if self.sim_clock > self.trained_sim_time + self.max_lead_s:
            return "ahead_of_trainer"
        return None

    def may_step(self) -> bool:
        return self.hold_reason() is None

    def advance(self, dt: float) -> None:
        """One world step of ``dt`` simulated seconds has been taken."""
        self.sim_clock += dt
