"""`ducf chaos`: a hostile peer for testing a running federation (chaos engineering, bounded).

It joins a router like any client, listens to the live DUCF traffic it can see, and republishes on
the same keys what an attacker or a buggy peer could send: *valid-looking extremes* (copies of live
messages that still decode — checksums recomputed — with values such as round 10⁹, rule action
1e39, density 1e308, clocks at 1e300, weights scaled 10⁴ or sign-flipped, a foreign run id) and
*garbage* (truncated, bit-flipped, NaN-laden, 4 MB blobs) and *limit attacks* (:func:`limit_attack`:
payloads over their kind's cap, msgpack bombs, 60 kB ids, forged and replayed models, versions of
2⁴⁰). The mutations are pure functions of a payload and a generator; the runner stops by itself after
``count`` messages or ``seconds``, is capped in count, rate and size, and refuses a router that is not
on this machine unless told ``--allow-remote``.
"""

from __future__ import annotations

import logging
import random
import threading
import time
from collections.abc import Callable
from typing import Annotated, Optional

import msgpack
import numpy as np
import typer

from common import keys
from common.codec import CodecError, decode, encode, weights_to_wire, wire_to_arrays
from common.messages import LocalUpdate, RoundStart, WireTensor, weights_checksum
from common.runtime import ConfigOpt, ConnectOpt, SetOpt, StopFlag, daemon_config, fail, setup_logging
from common.state_layout import EXPERIENCE_MARKER, EXPERIENCE_RECORD, LOSS_COLUMN, RULE_ACTION_COLUMN, STATE_DIM

log = logging.getLogger("ducf.chaos")
MAX_TEMPLATES = 64  # newest live payload per key kind, at most this many kinds
EXTREME_FLOATS = (1e39, -1e39, 1e300, -1e300, 1e308, 5e8, -1.0, 3.0001)
EXTREME_INTS = (10**9, 2**62, 2**63 - 1, 0)
MAX_CHAOS_COUNT = 100_000  # caps of the runner: whatever the options say
MAX_CHAOS_RATE_HZ = 1000.0
MAX_CHAOS_SECONDS = 3600.0
MAX_CHAOS_BYTES = 16 * 1024 * 1024
LIMIT_ATTACKS = ("oversize", "bomb", "long_id", "forged_model", "replayed_model", "huge_version")


def _rewrite_weights(weights: dict, rng: random.Random) -> dict:
    """The same tensors scaled by 10⁴, sign-flipped or filled with 1e30, with a checksum that matches."""
    factor = rng.choice((1e4, -1.0, 100.0))
    tensors = {}
    for name, t in weights.get("tensors", {}).items():
        data = np.frombuffer(t["data"], dtype="<f4").astype(np.float64) * factor
        tensors[name] = dict(t, data=np.clip(data, -1e30, 1e30).astype("<f4").tobytes())
    typed = {n: WireTensor(shape=tuple(t["shape"]), data=t["data"]) for n, t in tensors.items()}
    return {"tensors": tensors, "checksum": weights_checksum(typed)}


def extreme_copy(payload: bytes, rng: random.Random) -> bytes | None:
    """A copy of a live DUCF message that decodes and passes the schema but claims absurd values."""
    if payload[:1] == bytes([EXPERIENCE_MARKER]) and len(payload) % EXPERIENCE_RECORD.itemsize == 0:
        records = np.frombuffer(payload, dtype=EXPERIENCE_RECORD).copy()  # a binary experience record
        field = rng.choice(("state", "action", "loss", "sim_time"))
        value = rng.choice(EXTREME_FLOATS)
        with np.errstate(over="ignore"):
            if field == "sim_time":
                records["sim_time"] = value
            else:
                column = {"state": slice(0, STATE_DIM), "action": RULE_ACTION_COLUMN, "loss": LOSS_COLUMN}[field]
                records["values"][:, column] = value
        return records.tobytes()
    try:
        obj = msgpack.unpackb(payload, raw=False)
    except Exception:
        return None
    if not isinstance(obj, dict):
        return None
    fields = [k for k, v in obj.items() if k not in ("schema_version", "kind", "intersection", "vehicle_id")
              and (isinstance(v, (int, float, bytes, dict)) and not isinstance(v, bool) or k == "run_id")]
    for key in rng.sample(fields, k=min(len(fields), rng.randint(1, 2))):
        value = obj[key]
        if key == "run_id":
            obj[key] = "%016x" % rng.getrandbits(64)
        elif key == "weights" and isinstance(value, dict):
            obj[key] = _rewrite_weights(value, rng)
        elif isinstance(value, bytes) and len(value) % 4 == 0:  # states: float32 bytes
            obj[key] = np.full(len(value) // 4, rng.choice(EXTREME_FLOATS), dtype="<f4").tobytes()
        elif isinstance(value, int):
            obj[key] = rng.choice(EXTREME_INTS)
        elif isinstance(value, float):
            obj[key] = rng.choice(EXTREME_FLOATS)
    return msgpack.packb(obj, use_bin_type=True)


def garbage_copy(payload: bytes, rng: random.Random) -> bytes:
    """A payload that must not decode: truncated, bit-flipped, NaN-laden, or a 4 MB blob."""
    how = rng.randrange(5)
    if how == 0:
        return payload[: rng.randrange(max(len(payload), 1))]
    if how == 1:
        i = rng.randrange(max(len(payload), 1))
        return payload[:i] + bytes([payload[i] ^ (1 << rng.randrange(8))]) + payload[i + 1:] if payload else b"\xff"
    if how == 2:
        try:
            obj = msgpack.unpackb(payload, raw=False)
            if isinstance(obj, dict):
                obj.update({k: float("nan") for k, v in obj.items() if isinstance(v, float)})
                return msgpack.packb(obj, use_bin_type=True)
        except Exception:
            pass
        return b"\xc1"
    if how == 3:  # over every kind's cap, under Zenoh's 8 MiB transport limit (common/wire_limits.py)
        return rng.randbytes(4 * 1024 * 1024)
    return rng.randbytes(rng.randrange(1, 512))


def limit_attack(key: str, payload: bytes, rng: random.Random, older: bytes | None = None) -> tuple[str, bytes, str] | None:
    """(key, payload, attack name) of one attack on the limits before decoding, made from a live message
    on ``key``; ``older`` is an earlier payload of the same key (for a replay). None when none applies."""
    attack = rng.choice(LIMIT_ATTACKS)
    if attack == "oversize":  # just over the largest cap of any kind, under Zenoh's transport limit
        return key, rng.randbytes(2 * 1024 * 1024), attack
    if attack == "bomb":  # a payload under its cap that unpacks into thousands of map entries
        return key, msgpack.packb({str(i): None for i in range(6_000)}), attack  # ~40 kB: under a model cap
    if attack == "long_id":
        if "/vehicle/" in key:  # a 60 kB vehicle id on the key
            prefix, _, rest = key.partition("/vehicle/")
            return f"{prefix}/vehicle/{'v' * 60_000}/{rest.split('/', 1)[-1]}", payload, attack
        try:
            obj = msgpack.unpackb(payload, raw=False)
        except Exception:
            return None
        if isinstance(obj, dict) and "intersection" in obj:
            return key, msgpack.packb(dict(obj, intersection="x" * 60_000), use_bin_type=True), attack
        return None
    try:
        obj = msgpack.unpackb(payload, raw=False)
    except Exception:
        return None
    if not isinstance(obj, dict) or not isinstance(obj.get("weights"), dict):
        return None  # the model attacks need a model-carrying message
    if attack == "forged_model":  # negated weights, checksum recomputed: integrity holds, origin does not
        weights = obj["weights"]
        tensors = {n: dict(t, data=(-np.frombuffer(t["data"], dtype="<f4")).astype("<f4").tobytes())
                   for n, t in weights.get("tensors", {}).items()}
        typed = {n: WireTensor(shape=tuple(t["shape"]), data=t["data"]) for n, t in tensors.items()}
        return key, msgpack.packb(dict(obj, weights={"tensors": tensors, "checksum": weights_checksum(typed)}), use_bin_type=True), attack
    if attack == "replayed_model":
        return (key, older, attack) if older is not None and older != payload else None
    field = "global_version" if "global_version" in obj and "version" not in obj else "version"
    return key, msgpack.packb(dict(obj, **{field: 2**40}), use_bin_type=True), attack


class HostilePeer:
    """Learns live payloads from a subscription on ``ducf/**`` and republishes mutated copies."""

    def __init__(self, session, seed: int = 0, extreme_share: float = 0.6, limit_share: float = 0.0) -> None:
        self.session, self.rng, self.extreme_share, self.limit_share = session, random.Random(seed), extreme_share, limit_share
        self.templates: dict[str, tuple[str, bytes]] = {}  # key kind → (key, payload)
        self.older: dict[str, bytes] = {}  # key kind → the payload before the newest (for replays)
        self.sent = {"extreme": 0, "garbage": 0, "limits": 0}
        self.attacks: dict[str, int] = {}
        self._lock = threading.Lock()

    def learn(self, sample) -> None:
        key = str(sample.key_expr)
        if key.startswith(("ducf/alive", "ducf/stats")):
            return
        kind = "/".join(p for p in key.split("/") if not p.startswith("e") or not p[1:2].isdigit())
        if len(sample.payload) > MAX_CHAOS_BYTES:
            return
        with self._lock:
            if kind in self.templates or len(self.templates) < MAX_TEMPLATES:
                if kind in self.templates:
                    self.older[kind] = self.templates[kind][1]
                self.templates[kind] = (key, sample.payload.to_bytes())

    def learn_served(self, timeout_s: float = 0.3) -> None:
        """Also learn what the daemons serve (the open round, the newest models and thresholds), so the attack
        covers the round key from its start instead of from the next round on."""
        for key in (keys.CLOUD_ROUND, keys.cloud_model(), "ducf/edge/*/model", "ducf/edge/*/threshold"):
            try:
                for reply in self.session.get(key, timeout=timeout_s):
                    if reply.ok is not None:
                        self.learn(reply.ok)
            except Exception as exc:  # a router that refuses the query (an ACL): learn from the traffic alone
                log.debug("chaos: get %s failed: %s", key, exc)

    def send_one(self) -> bool:
        with self._lock:
            if not self.templates:
                return False
            kind = self.rng.choice(sorted(self.templates))
            (key, payload), older = self.templates[kind], self.older.get(kind)
        if self.rng.random() < self.limit_share:
            made = limit_attack(key, payload, self.rng, older)
            if made is None:
                return False
            key, data, attack = made
            if not self._put(key, data):
                return False
            self.sent["limits"] += 1
            self.attacks[attack] = self.attacks.get(attack, 0) + 1
            return True
        extreme = self.rng.random() < self.extreme_share
        data = extreme_copy(payload, self.rng) if extreme else garbage_copy(payload, self.rng)
        if data is None or not self._put(key, data):
            return False
        self.sent["extreme" if extreme else "garbage"] += 1
        return True

    def _put(self, key: str, data: bytes) -> bool:
        """Publish; a put the session refuses (a key that is no key expression, a payload over the transport's
        limit) is counted as refused by the transport and the attack goes on."""
        try:
            self.session.put(key, data[:MAX_CHAOS_BYTES])
            return True
        except Exception:  # zenoh.ZError
            self.sent["transport_refused"] = self.sent.get("transport_refused", 0) + 1
            return False

    def run(self, count: int, seconds: float, rate_hz: float, stop: Callable[[], bool] = lambda: False) -> dict:
        """Send up to ``count`` messages at ``rate_hz`` for at most ``seconds``; returns what was sent."""
        import zenoh

        # remote samples only: the peer must not learn (and then mutate) its own attacks
        sub = self.session.declare_subscriber("ducf/**", self.learn, allowed_origin=zenoh.Locality.REMOTE)
        self.learn_served()
        deadline = time.monotonic() + seconds
        try:
            while sum(self.sent.values()) < count and time.monotonic() < deadline and not stop():
                self.send_one()
                time.sleep(1.0 / rate_hz)
        finally:
            sub.undeclare()
        log.info("chaos_done %s", " ".join(f"{k}={v}" for k, v in self.sent.items()))
        return dict(self.sent)


POISONS = ("sign_flip", "scale100", "density_lie")


def poisoned_arrays(kind: str, global_arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """What a Byzantine trainer sends back for ``global_arrays``: −w, 100·w, or w unchanged (a lazy trainer
    whose only lie is its density)."""
    factor = {"sign_flip": -1.0, "scale100": 100.0, "density_lie": 1.0}[kind]
    return {n: (a * factor).astype(np.float32) for n, a in global_arrays.items()}


class PoisonedTrainer:
    """A Byzantine edge trainer: alive under ``trainer/{x}``, it answers every round of the run it sees
    with a poisoned LocalUpdate (:func:`poisoned_arrays`), claiming ``density`` veh/lane/hour."""

    def __init__(self, session, intersection: str, kind: str, density: float) -> None:
        if kind not in POISONS:
            raise ValueError(f"unknown poison {kind!r}; choose one of {', '.join(POISONS)}")
        self.session, self.intersection, self.kind, self.density = session, intersection, kind, density
        self.answered: set[tuple[str, int]] = set()
        self._pending: list[bytes] = []
        self._lock = threading.Lock()

    def on_round(self, sample) -> None:
        with self._lock:
            self._pending.append(sample.payload.to_bytes())

    def answer(self, payload: bytes) -> None:
        try:
            msg = decode(payload, RoundStart)
        except CodecError:
            return
        if (msg.run_id, msg.round) in self.answered:
            return
        self.answered.add((msg.run_id, msg.round))
        update = LocalUpdate(run_id=msg.run_id, round=msg.round, intersection=self.intersection, density=self.density, samples=1000,
                             train_loss=0.01, steps=1, weights=weights_to_wire(poisoned_arrays(self.kind, wire_to_arrays(msg.weights))),
                             state_features=msg.state_features)
        self.session.put(keys.cloud_update(self.intersection), encode(update))
        log.info("poisoned_update round=%d kind=%s density=%g", msg.round, self.kind, self.density)

    def run(self, seconds: float, stop: Callable[[], bool] = lambda: False) -> int:
        sub = self.session.declare_subscriber(keys.CLOUD_ROUND, self.on_round)
        token = self.session.liveliness().declare_token(keys.alive(keys.ROLE_ET, self.intersection))
        deadline = time.monotonic() + seconds
        try:
            while time.monotonic() < deadline and not stop():
                with self._lock:
                    pending, self._pending = self._pending, []
                for payload in pending:
                    self.answer(payload)
                time.sleep(0.05)
        finally:
            token.undeclare()
            sub.undeclare()
        return len(self.answered)


def chaos(
    connect: ConnectOpt = None,
    count: Annotated[int, typer.Option(help="messages to send at most")] = 2000,
    seconds: Annotated[float, typer.Option(help="seconds to run at most")] = 60.0,
    rate: Annotated[float, typer.Option(help="messages per second")] = 100.0,
    seed: Annotated[int, typer.Option(help="seed of the mutations")] = 0,
    extreme_share: Annotated[float, typer.Option(help="share of valid-looking extremes (the rest is garbage)")] = 0.6,
    limit_share: Annotated[float, typer.Option(
        help=f"share of attacks on the limits before decoding ({', '.join(LIMIT_ATTACKS)}), taken first")] = 0.0,
    allow_remote: Annotated[bool, typer.Option(help="allow a router that is not on this machine (one you run)")] = False,
    poison: Annotated[Optional[str], typer.Option(help=f"instead: act as a Byzantine trainer ({', '.join(POISONS)})")] = None,
    intersection: Annotated[str, typer.Option(help="the Byzantine trainer's intersection id")] = "Z",
    density: Annotated[float, typer.Option(help="the density the Byzantine trainer claims")] = 2100.0,
    config: ConfigOpt = None,
    set_: SetOpt = None,
) -> None:
    """Publish hostile copies of the live DUCF traffic (extremes that decode, and garbage), then stop;
    or, with --poison, take part in every round for --seconds as a Byzantine trainer.

    For testing a deployment's trust boundary on a router you run; never point it at one you don't.
    """
    import zenoh

    from common.zenoh_session import make_config

    setup_logging(False, "INFO")
    if count < 1 or seconds <= 0 or rate <= 0 or not 0 <= extreme_share <= 1 or not 0 <= limit_share <= 1:
        fail("--count, --seconds and --rate must be positive and --extreme-share and --limit-share in [0, 1]")
    if count > MAX_CHAOS_COUNT or rate > MAX_CHAOS_RATE_HZ or seconds > MAX_CHAOS_SECONDS:
        fail(f"ducf chaos is capped at --count {MAX_CHAOS_COUNT}, --rate {MAX_CHAOS_RATE_HZ:g} and --seconds {MAX_CHAOS_SECONDS:g}")
    if poison is not None and poison not in POISONS:
        fail(f"--poison must be one of {', '.join(POISONS)}, got {poison!r}")
    cfg = daemon_config(config, set_, connect)
    remote = [e for e in cfg.zenoh.connect if not is_loopback_endpoint(e)]
    if remote and not allow_remote:
        fail(f"ducf chaos attacks only routers on this machine (loopback); {remote} is not: pass --allow-remote "
             "for a router you run elsewhere")
    try:
        session = zenoh.open(make_config(cfg.zenoh, connect_timeout_s=5.0))
    except Exception as exc:
        fail(f"no router at {list(cfg.zenoh.connect)}: {exc}", code=3)
    stop = StopFlag()
    with session:
        if poison is not None:
            rounds = PoisonedTrainer(session, intersection, poison, density).run(seconds, stop=lambda: bool(stop))
            typer.echo(f"poisoned_rounds={rounds}")
            return
        peer = HostilePeer(session, seed, extreme_share, limit_share)
        sent = peer.run(count, seconds, rate, stop=lambda: bool(stop))
    # what was sent, and the key kinds it had learned (and so attacked), e.g. ducf/cloud/round
    attacks = ",".join(f"{k}:{v}" for k, v in sorted(peer.attacks.items()))
    typer.echo(" ".join(f"{k}={v}" for k, v in sent.items()) + " kinds=" + ",".join(sorted(peer.templates))
               + (f" attacks={attacks}" if attacks else ""))


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (``tcp/127.0.0.1:7447``, ``tls/localhost:7447``, ``tcp/[::1]:7447``) is on this machine."""
    import ipaddress

    address = endpoint.split("/", 1)[-1].split("#", 1)[0]
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
