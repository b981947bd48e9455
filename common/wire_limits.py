"""How large each message kind may be: the caps a receiver checks before it copies or unpacks a payload.

Limits come in layers (docs/DESIGN-CHOICES.md, "Limits before decoding", has the table with the sizes
measured for the default policy):

1. Zenoh's transport refuses any message over :data:`TRANSPORT_MAX_MESSAGE_SIZE` on every session and
   router DUCF configures or ships (its default is 1 GiB);
2. a receiver compares the payload's length with its kind's ``max_bytes`` before copying it out of
   Zenoh's buffer (``oversize``);
3. msgpack unpacks with the kind's element limits, so a small payload cannot expand into millions of
   map entries or strings (``too_many_items``) — a 16 MB map of ``{"": nil}`` items once took a daemon
   from 78 MB to 1.2 GB before its schema was ever checked.

The caps are derived from the policy's size (``learning.hidden``) and ``limits.max_batch_vehicles``,
so a larger configured model raises them with it; each is about twice the largest legitimate message.
"""

from __future__ import annotations

import math

from common.codec import WireLimit
from common.messages import EXPERIENCE_RECORD, SNAPSHOT_MAX_VEHICLES, SNAPSHOT_VEHICLE
from common.policy import expected_shapes

#: Zenoh's ``transport/link/rx/max_message_size`` everywhere DUCF sets it: above every kind's cap below
#: at the default sizes, and above the largest stats reply (JSON counters, well under 1 MB)
TRANSPORT_MAX_MESSAGE_SIZE = 8 * 1024 * 1024
_MODEL_OVERHEAD = 4096  # field names, ids, checksum, strategy, tensor names and shapes (about 1 kB measured)
_SMALL_BYTES = 4096  # clocks, thresholds, metrics: about 150 to 400 bytes each


def model_bytes(hidden: int) -> int:
    """The float32 weight bytes of the policy with ``hidden`` units (24 kB at 64)."""
    return 4 * sum(math.prod(s) for s in expected_shapes(hidden).values())


def wire_limits(hidden: int = 64, max_batch_vehicles: int = 10_000) -> dict[str, WireLimit]:
    """Message kind → its limit, for a policy of ``hidden`` units and batches of up to ``max_batch_vehicles``."""
    weights = model_bytes(hidden)
    largest_tensor = 4 * max(math.prod(s) for s in expected_shapes(hidden).values())
    model = WireLimit(max_bytes=2 * weights + _MODEL_OVERHEAD, max_bin_len=largest_tensor)
    record, vid = EXPERIENCE_RECORD.itemsize, 64 + 2
    batch = WireLimit(max_bytes=max_batch_vehicles * (record + vid) + _SMALL_BYTES, max_array_len=max_batch_vehicles,
                      max_bin_len=max_batch_vehicles * record)
    small = WireLimit(max_bytes=_SMALL_BYTES)
    vehicles = SNAPSHOT_MAX_VEHICLES * SNAPSHOT_VEHICLE.itemsize
    snapshot = WireLimit(max_bytes=vehicles + _SMALL_BYTES, max_bin_len=vehicles)
    return {"edge_model": model, "round_start": model, "local_update": model, "global_model": model,
            "experience_batch": batch, "threshold": small, "clock": small, "edge_metrics": small, "snapshot": snapshot}


def limits_from_config(cfg) -> dict[str, WireLimit]:
    """:func:`wire_limits` of a :class:`~common.config.DUCFConfig`."""
    return wire_limits(cfg.learning.hidden, cfg.limits.max_batch_vehicles)
