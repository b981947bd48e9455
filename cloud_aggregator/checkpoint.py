"""Round checkpoints of the cloud aggregator, so it resumes after a restart (docs/ARCHITECTURE.md, "Learning").

One file per round, ``round-{r:05d}.ducf``: a msgpack map with a schema version and the global weights
in the wire form of :func:`common.codec.weights_to_wire` (float32 bytes + checksum) — never pickle, so
loading a checkpoint runs no code. Files are written to a temporary name, fsynced and renamed, so a
crash leaves either the old set or the new file complete; the newest ``keep`` are kept. Loading takes
the newest file that reads and validates (weights within ``max_abs`` when given); a newer file that
does not is renamed ``….quarantined`` (kept for inspection, never read again) and reported.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from common.codec import CodecError, weights_to_wire, wire_to_arrays
from common.messages import WireWeights

log = logging.getLogger(__name__)
CHECKPOINT_SCHEMA = 1
KEEP = 3
_NAME = re.compile(r"^round-(\d+)\.ducf$")
_TMP_SUFFIX = ".tmp"
QUARANTINE_SUFFIX = ".quarantined"


@dataclass
class Checkpoint:
    """The aggregator's state after a round: global weights, round, strategy name, model version, extras."""

    round: int
    arrays: dict[str, np.ndarray]
    strategy: str
    version: int
    extra: dict[str, Any] = field(default_factory=dict)


class _CheckpointFile(BaseModel):
    """The validated layout of a checkpoint file."""

    model_config = ConfigDict(extra="forbid")
    schema_version: Literal[1]
    kind: Literal["ducf-checkpoint"]
    round: int = Field(ge=0, strict=True)
    strategy: str = Field(strict=True)
    version: int = Field(ge=0, strict=True)
    extra: dict[str, Any]
    weights: WireWeights


def checkpoint_path(directory: str | Path, round_: int) -> Path:
    return Path(directory) / f"round-{round_:05d}.ducf"


def _checkpoints(directory: Path) -> list[tuple[int, Path]]:
    """(round, path) of every checkpoint file in ``directory``, newest first."""
    found = [(int(m.group(1)), p) for p in directory.iterdir() if p.is_file() and (m := _NAME.match(p.name))]
    return sorted(found, reverse=True)


def save_checkpoint(directory: str | Path, checkpoint: Checkpoint, keep: int = KEEP) -> Path:
    """Write ``checkpoint`` atomically as ``round-{r:05d}.ducf`` and delete all but the newest ``keep``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if checkpoint.round < 0:
        raise ValueError(f"round must be non-negative, got {checkpoint.round}")
    if keep < 1:
        raise ValueError(f"keep must be at least 1, got {keep}")
    payload = {
        "schema_version": CHECKPOINT_SCHEMA, "kind": "ducf-checkpoint", "round": int(checkpoint.round),
        "strategy": checkpoint.strategy, "version": int(checkpoint.version), "extra": dict(checkpoint.extra),
        "weights": weights_to_wire(checkpoint.arrays).model_dump(),
    }
    try:
        data = msgpack.packb(payload, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"checkpoint extra is not msgpack-serialisable: {exc}") from None
    path = checkpoint_path(directory, checkpoint.round)
    tmp = path.with_name(f".{path.name}.{os.getpid()}{_TMP_SUFFIX}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(directory)
    for _, old in _checkpoints(directory)[keep:]:
        old.unlink(missing_ok=True)
    for stale in directory.glob(f".round-*.ducf.*{_TMP_SUFFIX}"):  # left by a crash mid-write
        stale.unlink(missing_ok=True)
    log.debug("checkpoint round %d written to %s (%d bytes)", checkpoint.round, path, len(data))
    return path


def _fsync_dir(directory: Path) -> None:
    """Make the rename itself durable (best effort: not every platform can open a directory)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def read_checkpoint(path: str | Path,
                    expected_shapes: Mapping[str, tuple[int, ...]] | None = None) -> Checkpoint:
    """One checkpoint file, validated (and shape-checked when ``expected_shapes``); ValueError if unusable."""
    path = Path(path)
    try:
        obj = msgpack.unpackb(path.read_bytes(), raw=False, strict_map_key=True)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc})") from None
    except Exception as exc:  # msgpack raises several unrelated types on garbage or truncation
        raise ValueError(f"{path}: not valid msgpack ({type(exc).__name__})") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: not a msgpack map")
    try:
        file = _CheckpointFile.model_validate(obj)
        arrays = wire_to_arrays(file.weights, expected_shapes)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise ValueError(f"{path}: invalid checkpoint at {'.'.join(map(str, first['loc']))}: {first['msg']}") from None
    except CodecError as exc:
        raise ValueError(f"{path}: {exc}") from None
    m = _NAME.match(path.name)
    if m and int(m.group(1)) != file.round:
        raise ValueError(f"{path}: holds round {file.round}, not the round in its name")
    return Checkpoint(round=file.round, arrays=arrays, strategy=file.strategy, version=file.version, extra=file.extra)


def load_latest_checkpoint(directory: str | Path,
                           expected_shapes: Mapping[str, tuple[int, ...]] | None = None,
                           max_abs: float | None = None,
                           on_quarantine: Callable[[Path, str], None] | None = None) -> Checkpoint | None:
    """The newest usable checkpoint in ``directory``; unusable newer ones are quarantined and skipped.

    None when the directory is missing or holds no usable checkpoint.
    """
    directory = Path(directory)
    if not directory.is_dir():
        return None
    for _, path in _checkpoints(directory):
        try:
            checkpoint = read_checkpoint(path, expected_shapes)
            if max_abs is not None and any(np.abs(a).max(initial=0.0) > max_abs for a in checkpoint.arrays.values()):
                raise ValueError(f"{path}: weights exceed |w| ≤ {max_abs:g}")
        except ValueError as exc:
            log.warning("quarantining checkpoint: %s", exc)
            path.replace(path.with_name(path.name + QUARANTINE_SUFFIX))
            if on_quarantine is not None:
                on_quarantine(path, str(exc))
            continue
        log.info("resuming from checkpoint %s (round %d)", path, checkpoint.round)
        return checkpoint
    return None
