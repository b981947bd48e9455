"""The secure profile: mutual TLS on every link and a default-deny access control list by role.

Each process holds a certificate whose common name (CN) is its role: ``aggregator``,
``trainer-{x}``, ``vehicle-{x}`` for every intersection ``x``, and ``monitor`` (read-only, for
``ducf status`` and ``ducf dashboard``). ``deploy/make_certs.sh`` makes them. The router
accepts only links whose client certificate its CA signed (``enable_mtls``), and its
``access_control`` block lets each CN do only what its role needs on the keys of ``common.keys``:

=============  ===========================================================================
CN             may
=============  ===========================================================================
vehicle-x      put ``ducf/edge/x/vehicle/*/experience``, x's batch, clock and metrics, and its
               snapshot ``ducf/view/x/snapshot``;
               subscribe to / get x's model and threshold, and the cloud's model;
               serve its counters ``ducf/stats/vehicle/x``;
               hold the token ``ducf/alive/vehicle/x``
trainer-x      put x's model, threshold and ``ducf/cloud/update/x``; serve x's model and threshold;
               subscribe to x's experience (single and batched) and clock, and to the
               cloud round and model (and get them); hold ``ducf/alive/trainer/x``
aggregator     the only one to put ``ducf/cloud/round`` and ``ducf/cloud/model`` and to
               serve them (it may also subscribe to them); subscribe to
               ``ducf/cloud/update/*`` and every edge's metrics; hold ``ducf/alive/aggregator/*``
monitor        subscribe to every edge's metrics, clock and threshold, every snapshot, and the
               cloud's round, model and updates (what the dashboard shows; never experience);
               get every tier's counters ``ducf/stats/**``
everyone       watch liveliness ``ducf/alive/**`` (who is up is no secret)
=============  ===========================================================================

The rules exist once, here: ``python -m deploy.secure_profile --write deploy/zenohd-secure.json5``
regenerates the router file for ``zenohd`` (certificates under ``/certs``), and
``tests/unit/test_deploy_files.py`` checks that the committed file is what this module generates.

How a grant becomes ACL rules. A router filters each message twice: on *ingress* from the face
that sent it and on *egress* to each face it forwards it to, with the subject of that face. With
``default_permission: deny`` both must be allowed, so a grant to publish on K allows ``put`` and
``delete`` in from that CN, and a grant to subscribe to K allows ``declare_subscriber`` in and
``put``/``delete`` out to it (queries and liveliness likewise). Declarations travel out too: a
declared publisher sends nothing until it has heard of a matching subscriber (write-side
filtering; checked: with the egress ``declare_subscriber`` rule removed, a vehicle's publisher never
matched and its experience never arrived), so the ``learn-subscribers`` rule of a CN lists exactly
the other roles' subscription keys that overlap what it may publish (``learn-queryables``
likewise for a querier). A rule matches a message only when one of its key expressions *includes*
the message's key, so a subscription wider than the grant (``ducf/**``) is refused outright rather
than narrowed.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common import keys
from common.wire_limits import TRANSPORT_MAX_MESSAGE_SIZE

#: the intersections of deploy/docker-compose.yml
COMPOSE_INTERSECTIONS: tuple[str, ...] = ("A", "B", "C", "D")
#: where the containers mount the certificate directory
CONTAINER_CERT_DIR = "/certs"
#: what zenohd listens on in the compose network
COMPOSE_LISTEN = "tls/[::]:7447"
#: common names that are not per-intersection
CN_AGGREGATOR = "aggregator"
CN_MONITOR = "monitor"
CN_ROUTER = "router"

_TLS = "transport/link/tls"
_PUBSUB = ("put", "delete")
_LIVELINESS_WATCH = ("declare_liveliness_subscriber", "liveliness_query")


def trainer_cn(x: str) -> str:
    return f"trainer-{keys.check_id(x, 'intersection id')}"


def vehicle_cn(x: str) -> str:
    return f"vehicle-{keys.check_id(x, 'intersection id')}"


@dataclass(frozen=True)
class Grant:
    """What one certificate common name may do, as key expressions."""

    publish: tuple[str, ...] = ()    # put / delete
    subscribe: tuple[str, ...] = ()  # declare_subscriber, and receive puts
    query: tuple[str, ...] = ()      # get, and receive replies
    serve: tuple[str, ...] = ()      # declare_queryable, receive queries, reply
    tokens: tuple[str, ...] = ()     # liveliness tokens it may declare
    watch: tuple[str, ...] = field(default=(keys.ALIVE_ALL,))  # liveliness subscribe / get


def role_grants(intersections: Iterable[str]) -> dict[str, Grant]:
    """The rights of every common name, for these intersections (the single source of the ACL)."""
    xs = [keys.check_id(x, "intersection id") for x in intersections]
    if not xs:
        raise ValueError("at least one intersection is needed")
    if len(set(xs)) != len(xs):
        raise ValueError(f"duplicate intersection ids in {xs}")
    grants: dict[str, Grant] = {
        CN_AGGREGATOR: Grant(
            publish=(keys.CLOUD_ROUND, keys.cloud_model()),
            # its own round and model too: a standby aggregator or a tool holding its key may follow them
            subscribe=(keys.cloud_update_all(), keys.edge_metrics_all(), keys.CLOUD_ROUND, keys.cloud_model()),
            serve=(keys.CLOUD_ROUND, keys.cloud_model(), keys.stats(keys.ROLE_CA, "cloud")),
            tokens=(f"{keys.PREFIX}/alive/{keys.ROLE_CA}/*",),  # whatever id it runs under
        ),
        # read-only: `ducf status` and `ducf dashboard` (the light feed: snapshots, clocks, thresholds,
        # metrics, the cloud's round, models and updates; never experience)
        CN_MONITOR: Grant(subscribe=(keys.edge_metrics_all(), keys.snapshot_all(), f"{keys.PREFIX}/edge/*/clock",
                                     f"{keys.PREFIX}/edge/*/threshold", keys.CLOUD_ROUND, keys.cloud_model(),
                                     keys.cloud_update_all()),
                          query=(keys.STATS_ALL,)),
    }
    for x in xs:
        grants[trainer_cn(x)] = Grant(
            publish=(keys.edge_model(x), keys.edge_threshold(x), keys.cloud_update(x)),
            subscribe=(keys.experience_all(x), keys.experience_batch(x), keys.edge_clock(x),
                       keys.CLOUD_ROUND, keys.cloud_model()),
            query=(keys.CLOUD_ROUND, keys.cloud_model()),
            serve=(keys.edge_model(x), keys.edge_threshold(x), keys.stats(keys.ROLE_ET, x)),
            tokens=(keys.alive(keys.ROLE_ET, x),),
        )
        grants[vehicle_cn(x)] = Grant(
            publish=(keys.experience_all(x), keys.experience_batch(x), keys.edge_clock(x), keys.edge_metrics(x),
                     keys.snapshot(x)),
            # the cloud's model too: with no trainer alive a vehicle drives the newest global model
            subscribe=(keys.edge_model(x), keys.edge_threshold(x), keys.cloud_model()),
            query=(keys.edge_model(x), keys.edge_threshold(x), keys.cloud_model()),
            serve=(keys.stats(keys.ROLE_VI, x),),
            tokens=(keys.alive(keys.ROLE_VI, x),),
        )
    return grants


def _intersects(a: str, b: str) -> bool:
    import zenoh  # noqa: PLC0415 - only for key-expression algebra

    return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


def _overlapping(wanted: Sequence[str], offered: Iterable[str]) -> tuple[str, ...]:
    """The ``offered`` key expressions that overlap any of ``wanted`` (sorted, unique)."""
    return tuple(sorted({o for o in offered if any(_intersects(o, w) for w in wanted)}))


def _rule(rule_id: str, flow: str, messages: Sequence[str], key_exprs: Sequence[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": sorted(set(key_exprs))}


def access_control(intersections: Iterable[str]) -> dict[str, Any]:
    """The router's ``access_control`` block: default deny, one subject and its allow rules per CN."""
    grants = role_grants(intersections)
    all_subscriptions = [k for g in grants.values() for k in g.subscribe]
    all_queryables = [k for g in grants.values() for k in g.serve]
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for cn, g in grants.items():
        mine: list[dict[str, Any]] = []
        candidates = [
            # data this CN sends, and the subscriptions/queryables it must learn of to send it
            ("publish", "ingress", _PUBSUB, g.publish),
            ("learn-subscribers", "egress", ("declare_subscriber",), _overlapping(g.publish, all_subscriptions)),
            ("query", "ingress", ("query",), g.query),
            ("learn-queryables", "egress", ("declare_queryable",), _overlapping(g.query, all_queryables)),
            ("receive-replies", "egress", ("reply",), g.query),
            # data this CN receives
            ("subscribe", "ingress", ("declare_subscriber",), g.subscribe),
            ("receive", "egress", _PUBSUB, g.subscribe),
            ("serve", "ingress", ("declare_queryable",), g.serve),
            ("receive-queries", "egress", ("query",), g.serve),
            ("reply", "ingress", ("reply",), g.serve),
            # liveliness
            ("declare-token", "ingress", ("liveliness_token",), g.tokens),
            ("watch", "ingress", _LIVELINESS_WATCH, g.watch),
            ("receive-tokens", "egress", ("liveliness_token",), g.watch),
        ]
        for what, flow, messages, key_exprs in candidates:
            if key_exprs:
                mine.append(_rule(f"{cn}:{what}", flow, messages, key_exprs))
        rules.extend(mine)
        subjects.append({"id": cn, "cert_common_names": [cn]})
        policies.append({"id": cn, "subjects": [cn], "rules": [r["id"] for r in mine]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _cert(cert_dir: str | Path, name: str) -> str:
    """``cert_dir/name`` with ``/`` (the paths are read by zenoh, often inside a Linux container)."""
    return f"{str(cert_dir).rstrip('/')}/{name}"


def write_secure_router_config(cert_dir: str | Path, listen_endpoint: str,
                               intersections: Iterable[str] = COMPOSE_INTERSECTIONS) -> dict[str, Any]:
    """The secure router's whole config as a json5-equivalent dict (for zenohd or a Python router).

    ``cert_dir`` holds what ``make_certs.sh`` wrote (``ca.pem``, ``router.pem``, ``router.key``);
    ``listen_endpoint`` is a ``tls/...`` endpoint. Nothing is written: the name says what the dict
    is for (``--write`` on the command line writes it as json5).
    """
    if not listen_endpoint.startswith("tls/"):
        raise ValueError(f"the secure router listens on TLS only, got {listen_endpoint!r}")
    return {
        "mode": "router",
        "listen": {"endpoints": [listen_endpoint]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "shared_memory": {"enabled": False},
            "link": {
                # TLS only: a tcp/ endpoint added by mistake is refused rather than left open
                "protocols": ["tls"],
                # the first layer of the size limits (common/wire_limits.py); Zenoh's default is 1 GiB
                "rx": {"max_message_size": TRANSPORT_MAX_MESSAGE_SIZE},
                "tls": {
                    "root_ca_certificate": _cert(cert_dir, "ca.pem"),
                    "listen_certificate": _cert(cert_dir, f"{CN_ROUTER}.pem"),
                    "listen_private_key": _cert(cert_dir, f"{CN_ROUTER}.key"),
                    "enable_mtls": True,
                    # the same identity when this router connects to another one (a mesh)
                    "connect_certificate": _cert(cert_dir, f"{CN_ROUTER}.pem"),
                    "connect_private_key": _cert(cert_dir, f"{CN_ROUTER}.key"),
                    "verify_name_on_connect": True,
                },
            },
        },
        "adminspace": {"enabled": False},
        "access_control": access_control(intersections),
    }


def client_tls_config(cert_dir: str | Path, role_cn: str) -> dict[str, Any]:
    """Zenoh config keys (``transport/link/tls/...`` → value) for a client holding ``role_cn``'s cert."""
    return {
        f"{_TLS}/root_ca_certificate": _cert(cert_dir, "ca.pem"),
        f"{_TLS}/connect_certificate": _cert(cert_dir, f"{role_cn}.pem"),
        f"{_TLS}/connect_private_key": _cert(cert_dir, f"{role_cn}.key"),
        f"{_TLS}/enable_mtls": True,
    }


def client_overrides(cert_dir: str | Path, role_cn: str) -> list[str]:
    """The same as DUCF ``--set`` overrides of ``[zenoh]`` (common.config.ZenohParams)."""
    return [f"zenoh.tls_root_ca={_cert(cert_dir, 'ca.pem')}",
            f"zenoh.tls_cert={_cert(cert_dir, f'{role_cn}.pem')}",
            f"zenoh.tls_key={_cert(cert_dir, f'{role_cn}.key')}"]


def to_zenoh_config(config: Mapping[str, Any]):
    """A ``zenoh.Config`` from a dict such as :func:`write_secure_router_config` returns."""
    import zenoh  # noqa: PLC0415

    return zenoh.Config.from_json5(json.dumps(config))


HEADER = """\
// GENERATED by `python -m deploy.secure_profile --write deploy/zenohd-secure.json5`: do not edit;
// change deploy/secure_profile.py (role_grants) and regenerate. A unit test checks they agree.
//
// The secured zenohd router of deploy/docker-compose.secure.yml (eclipse/zenoh:1.10.2):
// - TLS only, mutual: a client must present a certificate signed by /certs/ca.pem;
// - access_control, default deny: each certificate common name (aggregator, trainer-X,
//   vehicle-X, monitor) may put, subscribe, query, serve and declare liveliness tokens only on
//   its role's DUCF keys (see the module's docstring for the table).
// Certificates are read from /certs, the directory deploy/make_certs.sh writes, mounted read-only
// (router.pem/router.key: CN=router, SAN zenohd, localhost, 127.0.0.1).
// Intersections: {intersections}.
"""


def _flat(value: Any) -> bool:
    return isinstance(value, dict) and all(
        not isinstance(v, (dict, list)) or (isinstance(v, list) and all(not isinstance(i, (dict, list)) for i in v))
        for v in value.values())


def _dump(value: Any, indent: int = 0, path: str = "") -> str:
    """json5 text (strictly JSON plus comments): flat objects inline when short or inside a list, one
    rule per line, and a comment line before each common name's rules."""
    pad, inner = "  " * indent, "  " * (indent + 1)
    if isinstance(value, dict):
        inline = json.dumps(value)
        if not value or (_flat(value) and len(inline) + len(pad) <= 100):
            return inline
        items = [f"{inner}{json.dumps(k)}: {_dump(v, indent + 1, f'{path}/{k}')}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(value, list):
        if all(not isinstance(v, (dict, list)) for v in value):
            return json.dumps(value)
        out, group = [], None
        for v in value:
            if path.endswith("access_control/rules") and isinstance(v, dict):
                cn = str(v.get("id", "")).split(":")[0]
                if cn != group:
                    out.append(f"{inner}// {cn}")
                    group = cn
            out.append(f"{inner}{json.dumps(v) if _flat(v) else _dump(v, indent + 1, path)},")
        return "[\n" + "\n".join(out) + f"\n{pad}]"
    return json.dumps(value)


def render_json5(config: Mapping[str, Any], intersections: Sequence[str]) -> str:
    """The router file's text: the header comment and the config as json5 (JSON plus comments)."""
    return HEADER.format(intersections=", ".join(intersections)) + _dump(dict(config)) + "\n"


def compose_secure_router_text(intersections: Sequence[str] = COMPOSE_INTERSECTIONS) -> str:
    """What deploy/zenohd-secure.json5 must contain."""
    return render_json5(write_secure_router_config(CONTAINER_CERT_DIR, COMPOSE_LISTEN, intersections), intersections)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.secure_profile", description=__doc__.split("\n\n")[0])
    parser.add_argument("--write", metavar="FILE", help="write the router config (json5) here; '-' for stdout")
    parser.add_argument("--cert-dir", default=CONTAINER_CERT_DIR, help="certificate directory the router reads")
    parser.add_argument("--listen", default=COMPOSE_LISTEN, help="the router's TLS listen endpoint")
    parser.add_argument("--intersections", default=",".join(COMPOSE_INTERSECTIONS),
                        help="comma-separated intersection ids")
    args = parser.parse_args(argv)
    xs = [x.strip() for x in args.intersections.split(",") if x.strip()]
    text = render_json5(write_secure_router_config(args.cert_dir, args.listen, xs), xs)
    if args.write in (None, "-"):
        sys.stdout.write(text)
    else:
        Path(args.write).write_text(text)
        print(f"wrote {args.write}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
