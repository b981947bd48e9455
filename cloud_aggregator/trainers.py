"""Which edge trainers the cloud aggregator counts on: the live ones, from their liveliness tokens.

A trainer is live while its token ``ducf/alive/trainer/{x}`` is up (docs/ARCHITECTURE.md, "Zenoh":
a killed process's token vanishes within milliseconds, a silent network loss takes the lease). A round
expects the trainers live at its start and no others, so one that joins mid-round waits for the next
round and one that dies does not hold the round past its deadline (cloud_aggregator/rounds.py).

Pure: liveliness changes in, answers out. A change the tracker will not take is returned as a
:class:`Refusal` for the caller to count (``alive:bad_key``, ``alive:too_many_trainers``), so a peer
cannot grow the set past ``limits.max_trainers`` by declaring tokens.
"""

from __future__ import annotations

from typing import NamedTuple

from common import keys


class Refusal(NamedTuple):
    """Why a liveliness change was not taken (a fixed reason code) and what to show of it in the log."""

    reason: str
    detail: str


class TrainerTracker:
    """The live edge trainers, at most ``max_trainers`` of them."""

    def __init__(self, max_trainers: int):
        self.max_trainers = max_trainers
        self._alive: set[str] = set()

    def on_alive(self, key: str, up: bool) -> Refusal | None:
        """Take one token change on ``key``; tokens of other roles are ignored, keys that are no alive key
        and trainers past the cap are refused."""
        try:
            role, node = keys.parse_alive_key(key)
        except ValueError:
            return Refusal("bad_key", key[:120])
        if role != keys.ROLE_ET:
            return None
        if not up:
            self._alive.discard(node)
        elif node not in self._alive:
            if len(self._alive) >= self.max_trainers:
                return Refusal("too_many_trainers", node)
            self._alive.add(node)
        return None

    @property
    def alive(self) -> frozenset[str]:
        """The trainers live now."""
        return frozenset(self._alive)

    def is_alive(self, node: str) -> bool:
        return node in self._alive

    def expected_for_round(self) -> frozenset[str]:
        """What a round starting now waits for: the trainers live at its start."""
        return self.alive

    def enough_alive(self, needed: int) -> bool:
        """Whether at least ``needed`` trainers are live (the first round waits for this; see rounds.py)."""
        return len(self._alive) >= needed
