"""msgpack encoding of DUCF messages, and the only way received bytes become objects.

Decoding never unpickles and never trusts a payload: it checks size, msgpack well-formedness, that
the top level is a map, the ``kind`` and ``schema_version``, then validates strictly with pydantic
(weights: dtype, data length, finiteness, checksum). Every refusal is a :class:`CodecError` with one
line saying why, so a daemon can count, log once per kind and drop.

Experiences, the one message sent per vehicle per step, are not msgpack but fixed binary records
(:data:`common.state_layout.EXPERIENCE_RECORD`: a marker byte msgpack never uses, a version byte naming
the state layout, model version, simulated time, the 24 state values, the rule's action and the loss as
float32, 118 bytes for 104 bytes of content — the msgpack map of schema 1 took 236);
:func:`decode_experiences` checks their form in a vectorized way, and :mod:`common.validation` their values. A receiver of the other form refuses each clearly: msgpack
decoders see an invalid byte, this one names the msgpack map it got.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Mapping
from dataclasses import astuple, dataclass
from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import ValidationError

from common import metrics
from common.messages import MESSAGE_TYPES, SCHEMA_VERSION, WireTensor, WireWeights, weights_checksum
from common.state_layout import EXPERIENCE_MARKER, EXPERIENCE_RECORD, EXPERIENCE_WIRE_VERSIONS

DEFAULT_MAX_BYTES = 16 * 1024 * 1024
Msg = TypeVar("Msg")
_F32 = np.dtype("<f4")
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WireLimit:
    """The most one message of a kind may hold: bytes on the wire, and what msgpack may unpack from them
    (:mod:`common.wire_limits` has the table). Checked before the payload is copied or unpacked."""

    max_bytes: int
    max_map_len: int = 32  # every message has fewer than 20 fields; a weight set has 10 tensors
    max_array_len: int = 8  # tensor shapes
    max_str_len: int = 256  # ids are at most 64 characters, checksums 64, tensor names 200
    max_bin_len: int = 16  # bytes fields: only weights and experience records carry more

    def widest(self, other: "WireLimit") -> "WireLimit":
        """The limit of a receiver that takes either kind."""
        return WireLimit(*(max(a, b) for a, b in zip(astuple(self), astuple(other))))


class CodecError(ValueError):
    """A payload or weight set that cannot be used; the message says why in one line, ``reason`` in a word."""

    def __init__(self, message: str, reason: str = "schema") -> None:
        super().__init__(message)
        self.reason = reason


def encode(msg: Any) -> bytes:
    """The msgpack bytes of one message (a model from :mod:`common.messages`)."""
    if type(msg) not in MESSAGE_TYPES.values():
        raise CodecError(f"cannot encode {type(msg).__name__}: not a DUCF message")
    return msgpack.packb(msg.model_dump(), use_bin_type=True)


def _as_bytes(payload: Any) -> bytes:
    if hasattr(payload, "to_bytes"):  # zenoh.ZBytes, without importing zenoh here
        return payload.to_bytes()
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return bytes(payload)
    raise CodecError(f"payload must be bytes, got {type(payload).__name__}", "not_bytes")


def _one_line(exc: ValidationError) -> str:
    first = exc.errors()[0]
    where = ".".join(str(p) for p in first["loc"]) or "message"
    more = f" (+{exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return f"{where}: {first['msg']}{more}"


def kind_of(cls: type) -> str:
    """The ``kind`` a message class travels as."""
    return cls.model_fields["kind"].default


def limit_for(limits: Mapping[str, WireLimit] | None, expected: tuple[type, ...]) -> WireLimit | None:
    """The widest limit over the ``expected`` kinds, or None where ``limits`` has none for one of them."""
    if not limits:
        return None
    found = [limits.get(kind_of(cls)) for cls in expected]
    if any(f is None for f in found):
        return None
    widest = found[0]
    for f in found[1:]:
        widest = widest.widest(f)
    return widest


def decode(payload: Any, expected: type[Msg] | tuple[type[Msg], ...], *, max_bytes: int = DEFAULT_MAX_BYTES,
           limit: WireLimit | None = None) -> Msg:
    """Parse and validate one payload (bytes or zenoh.ZBytes) as one of the ``expected`` message classes.

    With a ``limit``, its byte cap is checked on the payload's length before anything is copied, and
    msgpack unpacks under its element limits: a bomb is refused while it is read, not after.
    """
    expected_types = expected if isinstance(expected, tuple) else (expected,)
    cap = max_bytes if limit is None else min(max_bytes, limit.max_bytes)
    size = len(payload) if hasattr(payload, "__len__") else None  # bytes and zenoh.ZBytes: before any copy
    if size is not None and size > cap:
        raise CodecError(f"payload of {size} bytes exceeds the limit of {cap} bytes", "oversize")
    data = _as_bytes(payload)
    if size is None and len(data) > cap:
        raise CodecError(f"payload of {len(data)} bytes exceeds the limit of {cap} bytes", "oversize")
    bounds = {} if limit is None else dict(max_map_len=limit.max_map_len, max_array_len=limit.max_array_len,
                                           max_str_len=limit.max_str_len, max_bin_len=limit.max_bin_len, max_ext_len=0)
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=False, **bounds)
    except ValueError as exc:
        if "exceeds max" in str(exc):  # one of the element limits: a bomb, or the wrong kind of message
            raise CodecError(f"payload holds more than its kind allows ({exc})", "too_many_items") from None
        raise CodecError(f"payload is not valid msgpack ({type(exc).__name__})", "not_msgpack") from None
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise CodecError(f"payload is not valid msgpack ({type(exc).__name__})", "not_msgpack") from None
    if not isinstance(obj, dict):
        raise CodecError(f"payload is not a msgpack map (got {type(obj).__name__})", "not_a_map")
    kind = obj.get("kind")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise CodecError(f"unknown message kind {kind!r}", "unknown_kind")
    if cls not in expected_types:
        names = ", ".join(t.model_fields["kind"].default for t in expected_types)
        raise CodecError(f"unexpected message kind {kind!r} (expected {names})", "wrong_kind")
    version = obj.get("schema_version")
    if type(version) is not int or version != SCHEMA_VERSION:  # not bool, not float
        raise CodecError(f"{kind}: unsupported schema_version {version!r} (expected {SCHEMA_VERSION})", "schema_version")
    try:
        return cls.model_validate(obj, strict=True)
    except ValidationError as exc:
        raise CodecError(f"invalid {kind}: {_one_line(exc)}") from None


def decode_experiences(data: bytes, features: str = "paper") -> np.ndarray:
    """The :data:`~common.state_layout.EXPERIENCE_RECORD` records in ``data`` (one or more) of the state layout
    `features` (``paper``, the wire's first version, when not given: a trainer passes its `state.features`),
    form-checked only."""
    size = EXPERIENCE_RECORD.itemsize
    if not data or len(data) % size:
        first = data[:1]
        if first and (0x80 <= first[0] <= 0x8F or first[0] in (0xDE, 0xDF)):
            raise CodecError("experience is a msgpack map: the sender speaks experience schema 1 (upgrade it)", "wire_form")
        raise CodecError(f"experience of {len(data)} bytes is not a whole number of {size}-byte records", "wire_form")
    records = np.frombuffer(data, dtype=EXPERIENCE_RECORD)
    version = EXPERIENCE_WIRE_VERSIONS[features]
    if (records["marker"] != EXPERIENCE_MARKER).any():
        raise CodecError(f"experience record marker is not {EXPERIENCE_MARKER:#x}", "wire_version")
    if (records["version"] != version).any():
        other = {v: f for f, v in EXPERIENCE_WIRE_VERSIONS.items()}.get(int(records["version"][0]))
        if other is not None:
            raise CodecError(f"experience states have the {other!r} layout, this trainer's are {features!r} "
                             "(state.features differs)", "other_state_features")
        raise CodecError(f"experience record version is not {version}", "wire_version")
    return records


class RejectCounter:
    """Decode-or-refuse for daemons: counts refusals per ``kind:reason``, logs the first of each (docs/ARCHITECTURE.md, "Wire").

    Reasons are fixed codes (the codec's :attr:`CodecError.reason`, :mod:`common.validation`'s, a
    daemon's own), never text a peer chose, so the counter stays small whatever arrives.
    """

    def __init__(self, logger: logging.Logger | None = None, limits: Mapping[str, WireLimit] | None = None) -> None:
        self.limits = dict(limits or {})  # message kind → WireLimit (common.wire_limits); none: the codec's 16 MB
        self.counts: Counter[str] = Counter()
        self._log = logger or log
        self._lock = threading.Lock()

    def refuse(self, kind: str, reason: str, detail: object = "") -> None:
        """Count one refused ``kind`` message for ``reason``; the first of each pair is logged with ``detail``."""
        label = f"{kind}:{reason}"
        metrics.refused(kind, reason)
        with self._lock:
            self.counts[label] += 1
            first = self.counts[label] == 1
        if first:
            self._log.warning("refused %s message: %s%s (further ones are only counted)", kind, reason,
                              f" ({detail})" if detail else "")

    def decode(self, payload: Any, expected: type[Msg] | tuple[type[Msg], ...], kind: str, *,
               max_bytes: int = DEFAULT_MAX_BYTES) -> Msg | None:
        """The message, or None after counting (and, the first time for its reason, logging) why not.

        ``payload`` may be a zenoh.ZBytes: its length is checked against the kind's limit before it is copied."""
        limit = limit_for(self.limits, expected if isinstance(expected, tuple) else (expected,))
        metrics.received(kind)
        try:
            return decode(payload, expected, max_bytes=max_bytes, limit=limit)
        except CodecError as exc:
            self.refuse(kind, exc.reason, exc)
            return None

    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self.counts.items()))


def weights_to_wire(arrays: Mapping[str, np.ndarray]) -> WireWeights:
    """float32 wire form of named arrays (cast from any float dtype); NaN/inf raise CodecError."""
    try:
        tensors = {}
        for name, array in arrays.items():
            a = np.ascontiguousarray(array, dtype=_F32)
            tensors[name] = WireTensor(shape=a.shape, data=a.tobytes())
        return WireWeights(tensors=tensors, checksum=weights_checksum(tensors))
    except ValidationError as exc:
        raise CodecError(f"cannot send weights: {_one_line(exc)}") from None


def check_shapes(shapes: Mapping[str, tuple[int, ...]], expected: Mapping[str, tuple[int, ...]]) -> None:
    """CodecError unless the names match exactly and every shape equals its expected shape."""
    missing, extra = sorted(set(expected) - set(shapes)), sorted(set(shapes) - set(expected))
    if missing or extra:
        raise CodecError(f"weight names differ: missing {missing}, unexpected {extra}", "wrong_shape")
    for name, shape in expected.items():
        if tuple(shapes[name]) != tuple(shape):
            raise CodecError(f"weight {name!r} has shape {tuple(shapes[name])}, expected {tuple(shape)}", "wrong_shape")


def wire_to_arrays(wire: WireWeights,
                   expected_shapes: Mapping[str, tuple[int, ...]] | None = None) -> dict[str, np.ndarray]:
    """Writable float32 arrays of a validated weight set, shape-checked when ``expected_shapes`` is given."""
    if expected_shapes is not None:
        check_shapes({n: t.shape for n, t in wire.tensors.items()}, expected_shapes)
    return {n: np.frombuffer(t.data, dtype=_F32).reshape(t.shape).astype(np.float32) for n, t in wire.tensors.items()}
