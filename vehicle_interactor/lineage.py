"""Which model a vehicle interactor's vehicles drive, and where it came from: a pure core, no I/O.

:class:`ModelLineage` is offered models the adapter (:mod:`vehicle_interactor.daemon`) has already
decoded, shape-checked, signature-checked and bounds-checked (:mod:`common.validation`), and answers
with a :class:`Decision`; it keeps no clock, no bus, no lock (the adapter holds one around it). The
rules are docs/DESIGN-CHOICES.md, "The global model on the road." and "Trust boundary" (stateful rules):

* an **edge model** (from this intersection's trainer) carries its ``version`` and the
  ``global_version`` it starts from. The first model of all may have any versions (a restarted
  vehicle meets a trainer far into its run); after that versions move in steps of at most
  ``max_version_step``, so a forged huge version cannot pin the road to it (``version_out_of_step``).
  One that starts from an older global model than the one driven is refused (``older_global``); one
  older than the edge model driven is passed over (the trainer's own earlier publication, late).
* a **global model** (from the cloud) is driven only while no trainer of the intersection is alive
  (a deployment, or a trainer down); with a trainer up, the trainer adopts it and passes it on as its
  edge model. It is taken when newer than the global version driven, within the same step bound.
* a **model file** (``vehicle.model_file``) is where a vehicle may start; it counts as a global model.

Versions on the road only grow. Whatever is offered, in whatever order:

1. ``global_version`` never decreases (every model taken descends from a global model at least as new);
2. from one edge model driven to the next, ``model_version`` never decreases;
3. so the position ``(global_version, model_version if an edge model is driven else 0)`` never
   decreases in lexicographic order. ``model_version`` alone does fall where an edge model follows a
   global or file model: the new lineage's edge models are numbered by the trainer that adopted it;
4. every take after the first moves ``global_version`` by at most ``max_version_step``, and an edge
   model after an edge model moves ``model_version`` by at most that; the first model is the one
   exception (nothing to step from);
5. once a model is driven one always is: ``source`` never returns to None, and ``policy`` is None
   exactly while ``source`` is.

tests/unit/test_lineage.py checks these with hypothesis over any sequence of offers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

GLOBAL_LOOKUP_EVERY_S = 2.0  # how often a vehicle with no trainer asks the cloud for its newest global model


@dataclass(frozen=True, slots=True)
class Decision:
    """What became of one offered message.

    ``taken``; ``refused`` for ``reason``, a fixed code the adapter counts on its RejectCounter (the
    message breaks a rule, so a peer is wrong or hostile); or ``passed_over`` for ``reason``: nothing is
    wrong with it and nothing is counted (an older publication of the lineage driven, a global model
    while a trainer is up).
    """

    outcome: Literal["taken", "refused", "passed_over"]
    reason: str | None = None

    @property
    def taken(self) -> bool:
        return self.outcome == "taken"

    @property
    def refused(self) -> bool:
        return self.outcome == "refused"


TAKEN = Decision("taken")


def refused(reason: str) -> Decision:
    return Decision("refused", reason)


def passed_over(reason: str) -> Decision:
    return Decision("passed_over", reason)


class ModelLineage:
    """The model the vehicles drive (``policy``, opaque here), its versions and its ``source``.

    ``model_version`` is that of the newest edge model taken (0: none yet); ``global_version`` is the
    global model driven, or the one the edge model driven descends from; ``source`` is ``"edge"``,
    ``"global"``, ``"file"`` or None (no model yet: the vehicles drive by the rule).
    """

    def __init__(self, max_version_step: int) -> None:
        self.max_version_step = max_version_step
        self.policy: Any = None
        self.model_version = 0
        self.global_version = 0
        self.source: str | None = None
        self.trainer_alive = False
        self._global_lookup_due = True
        self._last_global_lookup = -float("inf")

    def position(self) -> tuple[int, int]:
        """Where on the lineage the road is: (global version, edge version or 0); it never decreases."""
        return self.global_version, self.model_version if self.source == "edge" else 0

    # ------------------------------------------------------------------ offers
    def start_from_file(self, global_version: int, policy: Any) -> None:
        """Drive a model file's model (checked by common.model_file): a global model of that version."""
        self.policy, self.global_version, self.source = policy, global_version, "file"

    def offer_edge(self, version: int, global_version: int, policy: Any) -> Decision:
        """An edge model of this intersection's trainer, already validated: take it, refuse it or pass it over."""
        step = self.max_version_step
        if self.source == "edge" and version > self.model_version + step:
            return refused("version_out_of_step")
        if self.source is not None and global_version > self.global_version + step:
            return refused("version_out_of_step")
        if global_version < self.global_version:
            return refused("older_global")  # we drive a newer global model than this one starts from
        if self.source == "edge" and version < self.model_version:
            return passed_over("older_version")
        self.policy, self.model_version, self.global_version, self.source = policy, version, global_version, "edge"
        return TAKEN

    def offer_global(self, version: int, policy: Any) -> Decision:
        """The cloud's global model, already validated: driven only while no trainer of ours is alive."""
        if not self.takes_globals:
            return passed_over("trainer_alive")
        if self.source is not None and version > self.global_version + self.max_version_step:
            return refused("version_out_of_step")
        if self.source is not None and version <= self.global_version:
            return passed_over("not_newer")
        self.policy, self.global_version, self.source = policy, version, "global"
        return TAKEN

    # ------------------------------------------------------------------ the trainer, and asking the cloud
    @property
    def takes_globals(self) -> bool:
        """Whether a global model would be considered at all (the adapter decodes none otherwise)."""
        return not self.trainer_alive

    def trainer_up(self, up: bool) -> None:
        """The trainer's liveliness token appeared or vanished; a trainer gone makes a global lookup due."""
        self.trainer_alive = up
        if not up:
            self._global_lookup_due = True

    def global_lookup_due(self, now: float) -> bool:
        """Whether to ask the aggregator for its newest global model now (monotonic seconds): with no
        trainer alive, until one answer came, at most every GLOBAL_LOOKUP_EVERY_S."""
        return (not self.trainer_alive and self._global_lookup_due
                and now - self._last_global_lookup >= GLOBAL_LOOKUP_EVERY_S)

    def global_looked_up(self, asked_at: float, answered: bool) -> None:
        """A lookup was made at ``asked_at``; an answer (taken or not) ends the lookups until the trainer goes again."""
        self._last_global_lookup = asked_at
        if answered:
            self._global_lookup_due = False
