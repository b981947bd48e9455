"""Model files on disk: a msgpack GlobalModel or EdgeModel message, exactly as it travels."""

from __future__ import annotations

from pathlib import Path

from common.codec import decode, encode
from common.messages import EdgeModel, GlobalModel, WireWeights


def read_model_file(path: str | Path) -> WireWeights:
    """The weights of a model file; CodecError if it is not a valid model message."""
    return decode(Path(path).read_bytes(), (GlobalModel, EdgeModel)).weights


def write_model_file(path: str | Path, message: GlobalModel | EdgeModel) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(encode(message))
    tmp.replace(path)
    return path
