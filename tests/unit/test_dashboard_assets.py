"""The dashboard's page ships inside the package and loads nothing from the internet."""

from __future__ import annotations

import asyncio
import json
import re
import threading
import time
import tomllib
import urllib.request
from fnmatch import fnmatch
from pathlib import Path

import uvicorn
import websockets

from common.config import DUCFConfig
from common.zenoh_session import free_tcp_port
from deploy.dashboard.feed import Feed
from deploy.dashboard.server import STATIC, make_app

ROOT = Path(__file__).resolve().parents[2]


def test_every_asset_is_package_data_and_none_points_off_the_machine():
    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["deploy.dashboard"]
    assets = sorted(p for p in STATIC.iterdir() if p.is_file())
    assert {p.name for p in assets} >= {"index.html", "app.js", "style.css"}
    for path in assets:
        assert any(fnmatch(f"static/{path.name}", pattern) for pattern in patterns), path
        assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", path.read_text()), f"{path.name} loads a remote asset"


def test_the_app_serves_the_page_its_assets_the_geometry_and_the_state():
    port = free_tcp_port()
    server = uvicorn.Server(uvicorn.Config(make_app(Feed(DUCFConfig())), host="127.0.0.1", port=port, log_level="warning",
                                           lifespan="off"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        while not server.started:
            time.sleep(0.05)
        get = lambda path: urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5).read().decode()  # noqa: E731
        assert "DUCF" in get("/") and "ducfView" in get("/static/app.js")
        lanes = json.loads(get("/api/geometry"))["lanes"]
        assert [lane["name"] for lane in lanes] == ["N->S", "S->N", "E->W", "W->E"]
        assert lanes[0] == {"name": "N->S", "ax": 0.0, "ay": 1.0, "bx": -1.0, "by": 0.0}  # north of the centre, west of the line
        state = json.loads(get("/api/state"))
        assert state["intersections"] == {} and state["federation"]["round"] is None

        async def first_push():
            async with websockets.connect(f"ws://127.0.0.1:{port}/ws") as ws:
                return json.loads(await asyncio.wait_for(ws.recv(), 5))

        assert asyncio.run(first_push())["version"] == state["version"]
    finally:
        server.should_exit = True
        thread.join(10)
