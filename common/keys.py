"""The one module that owns DUCF's Zenoh key expressions (docs/ARCHITECTURE.md, "Wire").

Every tier builds and parses keys here, so a renamed key changes in one place and a malformed id
(one with ``/``, ``*`` or ``$`` that would widen or break a key expression) is refused at the edge.
"""

from __future__ import annotations

import re

PREFIX = "ducf"
#: the longest id (intersection, vehicle, node, role): a peer's id travels on keys, into stores and logs
MAX_ID_LEN = 64
_ID = f"[A-Za-z0-9_-]{{1,{MAX_ID_LEN}}}"
_ID_RE = re.compile(_ID)
_EXPERIENCE_RE = re.compile(f"{PREFIX}/edge/({_ID})/vehicle/({_ID})/experience")
_CLOUD_UPDATE_RE = re.compile(f"{PREFIX}/cloud/update/({_ID})")
_ALIVE_RE = re.compile(f"{PREFIX}/alive/({_ID})/({_ID})")
#: the leaf of every key under ``ducf/edge/<x>/`` (an experience key has its vehicle in between)
EDGE_LEAVES = ("experience", "experience_batch", "clock", "model", "threshold", "metrics")
_EDGE_RE = re.compile(f"{PREFIX}/edge/({_ID})/(?:vehicle/{_ID}/(experience)|(experience_batch|clock|model|threshold|metrics))")
_SNAPSHOT_RE = re.compile(f"{PREFIX}/view/({_ID})/snapshot")

ROLE_VI = "vehicle"
ROLE_ET = "trainer"
ROLE_CA = "aggregator"

CLOUD_ROUND = f"{PREFIX}/cloud/round"
ALIVE_ALL = f"{PREFIX}/alive/**"
STATS_ALL = f"{PREFIX}/stats/**"


def check_id(value: object, what: str = "id") -> str:
    """``value`` if it is a ``[A-Za-z0-9_-]`` string of 1 to :data:`MAX_ID_LEN` characters, else ValueError naming ``what``."""
    if not isinstance(value, str) or not _ID_RE.fullmatch(value):
        shown = value if not isinstance(value, str) or len(value) <= 80 else f"{value[:40]}… ({len(value)} characters)"
        raise ValueError(f"{what} must be 1 to {MAX_ID_LEN} letters, digits, '_' or '-', got {shown!r}")
    return value


def is_id(value: str) -> bool:
    """Whether ``value`` is a valid id (:func:`check_id` without the exception, for hot paths)."""
    return _ID_RE.fullmatch(value) is not None


def experience(x: str, vid: str) -> str:
    """Where vehicle ``vid`` of intersection ``x`` publishes its own experience."""
    return f"{PREFIX}/edge/{check_id(x, 'intersection id')}/vehicle/{check_id(vid, 'vehicle id')}/experience"


def experience_prefix(x: str) -> str:
    """``experience(x, vid) == experience_prefix(x) + vid + "/experience"``: for hot paths that build or
    parse many experience keys of one intersection (the vid must still pass :func:`is_id`)."""
    return f"{PREFIX}/edge/{check_id(x, 'intersection id')}/vehicle/"


def experience_all(x: str) -> str:
    """What the edge trainer of ``x`` subscribes to: every vehicle's experience."""
    return f"{PREFIX}/edge/{check_id(x, 'intersection id')}/vehicle/*/experience"


def experience_batch(x: str) -> str:
    """The optional batched mode: one message per step for all vehicles of ``x``."""
    return f"{PREFIX}/edge/{check_id(x, 'intersection id')}/experience_batch"


def _edge(x: str, leaf: str) -> str:
    return f"{PREFIX}/edge/{check_id(x, 'intersection id')}/{leaf}"


def edge_model(x: str) -> str:
    """Edge model of ``x``: published on update and served by a queryable (newest)."""
    return _edge(x, "model")


def edge_threshold(x: str) -> str:
    return _edge(x, "threshold")


def edge_clock(x: str) -> str:
    """VI → ET: the interactor's simulated clock, which paces the trainer's gradient steps."""
    return _edge(x, "clock")


def edge_metrics(x: str) -> str:
    return _edge(x, "metrics")


def edge_metrics_all() -> str:
    return f"{PREFIX}/edge/*/metrics"


def snapshot(x: str) -> str:
    """VI → viewer: the low-rate picture of ``x``'s vehicles, published only while a subscriber matches. Outside
    ``ducf/edge/**`` and ``ducf/cloud/**`` on purpose: the watchers of `ducf up` subscribe to those, and a
    subscriber there would make every interactor send snapshots nobody looks at."""
    return f"{PREFIX}/view/{check_id(x, 'intersection id')}/snapshot"


def snapshot_all() -> str:
    return f"{PREFIX}/view/*/snapshot"


def cloud_update(x: str) -> str:
    """Where the edge trainer of ``x`` sends its local model of a round."""
    return f"{PREFIX}/cloud/update/{check_id(x, 'intersection id')}"


def cloud_update_all() -> str:
    return f"{PREFIX}/cloud/update/*"


def cloud_model() -> str:
    """The newest global model: published each round and served by a queryable."""
    return f"{PREFIX}/cloud/model"


def alive_role(role: str) -> str:
    """Liveliness tokens of every node of one role."""
    return f"{PREFIX}/alive/{check_id(role, 'role')}/*"


def alive(role: str, node_id: str) -> str:
    """Liveliness token key of one running node."""
    return f"{PREFIX}/alive/{check_id(role, 'role')}/{check_id(node_id, 'node id')}"


def stats(role: str, node_id: str) -> str:
    """A daemon's counters (refusals included), served as JSON by a queryable: what `ducf status` shows."""
    return f"{PREFIX}/stats/{check_id(role, 'role')}/{check_id(node_id, 'node id')}"


def _parse(regex: re.Pattern[str], key: object, what: str) -> tuple[str, ...]:
    match = regex.fullmatch(str(key))
    if match is None:
        raise ValueError(f"{str(key)!r} is not {what}")
    return match.groups()


def parse_experience_key(key: object) -> tuple[str, str]:
    """``(intersection, vehicle_id)`` of an experience key (a str or a zenoh.KeyExpr)."""
    x, vid = _parse(_EXPERIENCE_RE, key, f"an experience key ({PREFIX}/edge/<x>/vehicle/<vid>/experience)")
    return x, vid


def parse_cloud_update_key(key: object) -> str:
    """The intersection id of a ``ducf/cloud/update/<x>`` key."""
    (x,) = _parse(_CLOUD_UPDATE_RE, key, f"a cloud update key ({PREFIX}/cloud/update/<x>)")
    return x


def parse_edge_key(key: object) -> tuple[str, str]:
    """``(intersection, leaf)`` of any key this module builds under ``ducf/edge/<x>/`` (the leaf is one of
    :data:`EDGE_LEAVES`): what a monitor needs to count traffic per intersection and kind."""
    x, experience, leaf = _parse(_EDGE_RE, key, f"an edge key ({PREFIX}/edge/<x>/<{'|'.join(EDGE_LEAVES)}>)")
    return x, experience or leaf


def parse_snapshot_key(key: object) -> str:
    """The intersection id of a ``ducf/view/<x>/snapshot`` key."""
    (x,) = _parse(_SNAPSHOT_RE, key, f"a snapshot key ({PREFIX}/view/<x>/snapshot)")
    return x


def parse_alive_key(key: object) -> tuple[str, str]:
    """``(role, node_id)`` of a liveliness key."""
    role, node_id = _parse(_ALIVE_RE, key, f"a liveliness key ({PREFIX}/alive/<role>/<id>)")
    return role, node_id
