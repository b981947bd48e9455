"""Model files on disk: a msgpack GlobalModel or EdgeModel message, exactly as it travels."""

from __future__ import annotations

from pathlib import Path

from common.codec import decode, encode
from common.messages import EdgeModel, GlobalModel, WireWeights


def read_model_message(path: str | Path) -> GlobalModel | EdgeModel:
    """The model message of a model file; CodecError if it is not a valid one, OSError if unreadable."""
    return decode(Path(path).read_bytes(), (GlobalModel, EdgeModel))


def read_model_file(path: str | Path) -> WireWeights:
    """The weights of a model file; CodecError if it is not a valid model message."""
    return read_model_message(path).weights


def global_version_of(msg: GlobalModel | EdgeModel) -> int:
    """The global model version a model message is (GlobalModel) or descends from (EdgeModel)."""
    return msg.version if isinstance(msg, GlobalModel) else msg.global_version


def write_model_file(path: str | Path, message: GlobalModel | EdgeModel) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(encode(message))
    tmp.replace(path)
    return path


def load_checked(path: str | Path, bounds, hidden: int):
    """(message, arrays) of a model file a daemon starts from, held to the trust boundary like a received
    model; ValueError with a one-line reason when it is unreadable, invalid or for another state layout."""
    from common.codec import wire_to_arrays
    from common.policy import expected_shapes
    from common.validation import edge_model_problem, global_model_problem

    try:
        msg = read_model_message(path)
        arrays = wire_to_arrays(msg.weights, expected_shapes(hidden))
    except (OSError, ValueError) as exc:
        raise ValueError(f"--model {path}: {exc}") from None
    problem = (global_model_problem if isinstance(msg, GlobalModel) else edge_model_problem)(bounds, msg, arrays)
    if problem is not None:
        raise ValueError(f"--model {path}: refused ({problem}; this daemon's state.features is {bounds.state_features!r})")
    return msg, arrays
