"""Stand-ins for a bus (common/bus.py) and its messages, so a daemon's callbacks run without a router."""

from __future__ import annotations

from common.bus import Message


class FakeSession:
    """Records every put as (key, payload)."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key, payload, **_kw) -> None:
        self.puts.append((str(key), bytes(payload)))


class FakePayload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data

    def __bytes__(self) -> bytes:
        return self.data

    def __len__(self) -> int:  # zenoh.ZBytes has a length too: receivers check it before copying
        return len(self.data)


def FakeSample(key: str, data: bytes) -> Message:  # noqa: N802 (it stands for a message class)
    """What the bus hands a subscriber, with a payload that is not ``bytes`` (as Zenoh's ZBytes is not)."""
    return Message(key, FakePayload(data))


class LengthOnlyPayload:
    """A payload of a given length whose bytes must never be copied out (a zenoh.ZBytes over its kind's cap)."""

    def __init__(self, size: int) -> None:
        self.size = size

    def __len__(self) -> int:
        return self.size

    def to_bytes(self) -> bytes:
        raise AssertionError("an oversized payload was copied before its length was checked")

    __bytes__ = to_bytes
