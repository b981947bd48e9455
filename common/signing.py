"""Ed25519 signatures on what steers the federation: who may have said a round start, a model or an update.

mTLS authenticates a *link* to a router, not the origin of a message that crossed a mesh of routers
(a roadside site router is physically exposed), and on the plain profile nothing authenticates
anything. So the aggregator signs every RoundStart and GlobalModel, each trainer its LocalUpdate and
EdgeModel, and receivers verify against public keys they were provisioned with
(docs/DESIGN-CHOICES.md, "Threat model"). Experience stays unsigned (volume) and is bounded by
validation. A replayed old signed message is still refused by the round and version rules.

Identities: ``aggregator`` and ``trainer-{x}``. A key set (``ducf keys init DIR``) is one private key
file per identity (``{identity}.key``: the 32-byte Ed25519 seed in hex, mode 0600) and ``public.json``
(identity → verify key in hex), the only file a receiver needs.

The signature covers the message's msgpack encoding without its ``signature`` field, so it binds
every field, the run id, round, version and weights included.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

import msgpack
from nacl.exceptions import BadSignatureError
from nacl.signing import SigningKey, VerifyKey

from common import keys

AGGREGATOR = "aggregator"
PUBLIC_FILE = "public.json"
MAX_PUBLIC_FILE_BYTES = 1 << 20


def trainer_identity(x: str) -> str:
    return f"trainer-{keys.check_id(x, 'intersection id')}"


def signer_of(msg) -> str:
    """Who must have signed ``msg``: the aggregator its rounds and global models, trainer-x x's models and updates."""
    kind = msg.kind
    if kind in ("round_start", "global_model"):
        return AGGREGATOR
    if kind in ("local_update", "edge_model"):
        return trainer_identity(msg.intersection)
    raise ValueError(f"{kind} messages are not signed")


def signed_bytes(msg) -> bytes:
    """What a signature covers: the message's encoding without its signature."""
    return msgpack.packb(msg.model_dump(exclude={"signature"}), use_bin_type=True)


def sign(msg, key: SigningKey):
    """A copy of ``msg`` carrying the signature of ``key``."""
    return msg.model_copy(update={"signature": key.sign(signed_bytes(msg)).signature})


class TrustedKeys:
    """The verify keys a receiver was provisioned with (``public.json``)."""

    def __init__(self, verify_keys: dict[str, VerifyKey]):
        self.verify_keys = dict(verify_keys)

    @classmethod
    def load(cls, path: str | Path) -> "TrustedKeys":
        """ValueError with a one-line reason when the file is unreadable or malformed."""
        path = Path(path)
        try:
            if path.stat().st_size > MAX_PUBLIC_FILE_BYTES:
                raise ValueError(f"{path} is larger than {MAX_PUBLIC_FILE_BYTES} bytes")
            data = json.loads(path.read_text())
            if not isinstance(data, dict):
                raise ValueError("not a JSON object")
            return cls({str(name): VerifyKey(bytes.fromhex(value)) for name, value in data.items()})
        except (OSError, ValueError, TypeError) as exc:
            raise ValueError(f"cannot read trusted keys {path}: {exc}") from None

    def problem(self, msg) -> str | None:
        """None when ``msg`` carries a valid signature of the identity that must have sent it; else the reason code."""
        if msg.signature is None:
            return "unsigned"
        key = self.verify_keys.get(signer_of(msg))
        if key is None:
            return "unknown_signer"
        try:
            key.verify(signed_bytes(msg), msg.signature)
        except BadSignatureError:
            return "bad_signature"
        return None


def load_signing_key(path: str | Path) -> SigningKey:
    """ValueError with a one-line reason when the key file is unreadable or not a key."""
    try:
        return SigningKey(bytes.fromhex(Path(path).read_text().strip()))
    except (OSError, ValueError, TypeError) as exc:
        raise ValueError(f"cannot read signing key {path}: {exc}") from None


def init_key_set(directory: str | Path, intersections: Iterable[str]) -> dict[str, Path]:
    """A fresh key set in ``directory``: the aggregator's and each trainer's private key, and public.json.

    Identities that already have a key keep it (so adding an intersection does not invalidate the others);
    returns identity → private key file."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    identities = [AGGREGATOR, *(trainer_identity(x) for x in intersections)]
    public_path = directory / PUBLIC_FILE
    public = json.loads(public_path.read_text()) if public_path.exists() else {}
    files = {}
    for identity in identities:
        path = directory / f"{identity}.key"
        if path.exists():
            key = load_signing_key(path)
        else:
            key = SigningKey.generate()
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(bytes(key).hex() + "\n")
        public[identity] = bytes(key.verify_key).hex()
        files[identity] = path
    tmp = public_path.with_name(f".{PUBLIC_FILE}.tmp")
    tmp.write_text(json.dumps(public, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, public_path)
    return files


class Signer:
    """What a daemon holds: its own signing key (None: it signs nothing) and the keys it trusts (None: it
    verifies nothing, the open profile of old). Built from ``[security]`` of the config."""

    def __init__(self, signing_key: SigningKey | None, trusted: TrustedKeys | None):
        self.signing_key, self.trusted = signing_key, trusted

    @classmethod
    def from_config(cls, cfg) -> "Signer":
        sec = cfg.security
        return cls(load_signing_key(sec.signing_key) if sec.signing_key else None,
                   TrustedKeys.load(sec.trusted_keys) if sec.trusted_keys else None)

    def sign(self, msg):
        return msg if self.signing_key is None else sign(msg, self.signing_key)

    def problem(self, msg) -> str | None:
        return None if self.trusted is None else self.trusted.problem(msg)
