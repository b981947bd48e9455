"""Zenoh configs built from ZenohParams (no network: configs are only inspected)."""

from __future__ import annotations

import json
import socket

import pytest

from common.config import ZenohParams
from common.zenoh_session import free_tcp_port, make_config, router_config


def get(conf, key):
    return json.loads(conf.get_json(key))


def test_client_defaults():
    conf = make_config(ZenohParams(connect=("tcp/127.0.0.1:7000",)))
    assert get(conf, "mode") == "client"
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7000"]
    assert get(conf, "listen/endpoints") == []
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "transport/shared_memory/enabled") is False
    assert get(conf, "connect/timeout_ms") == -1 and get(conf, "connect/exit_on_failure") is False
    assert get(make_config(ZenohParams(), connect_timeout_s=2.5), "connect/timeout_ms") == 2500


def test_shared_memory_and_peer_listen():
    conf = make_config(ZenohParams(mode="peer", connect=(), listen=("tcp/127.0.0.1:7001",), shared_memory=True))
    assert get(conf, "mode") == "peer"
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7001"]
    assert get(conf, "transport/shared_memory/enabled") is True


def test_tls_keys():
    params = ZenohParams(connect=("tls/localhost:7447",), listen=("tls/127.0.0.1:7448",),
                         tls_root_ca="ca.pem", tls_cert="node.pem", tls_key="node.key")
    tls = get(make_config(params), "transport/link/tls")
    assert tls["root_ca_certificate"] == "ca.pem" and tls["enable_mtls"] is True
    assert (tls["connect_certificate"], tls["connect_private_key"]) == ("node.pem", "node.key")
    assert (tls["listen_certificate"], tls["listen_private_key"]) == ("node.pem", "node.key")
    server_only = get(make_config(ZenohParams(tls_root_ca="ca.pem")), "transport/link/tls")
    assert server_only["connect_certificate"] is None and server_only["enable_mtls"] is None
    with pytest.raises(ValueError, match="tls_cert and zenoh.tls_key must be set together"):
        make_config(ZenohParams(tls_cert="node.pem"))


def test_router_config():
    conf = router_config(["tcp/127.0.0.1:7002"], {"transport/auth/usrpwd/user": "ducf"})
    assert get(conf, "mode") == "router"
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7002"]
    assert get(conf, "connect/endpoints") == []
    assert get(conf, "transport/shared_memory/enabled") is False
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "transport/auth/usrpwd/user") == "ducf"


def test_free_tcp_port_is_bindable():
    port = free_tcp_port()
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", port))
