"""The dashboard's web side: a Starlette app (served by uvicorn) over a :class:`~deploy.dashboard.feed.Feed`.

Routes: ``/`` the page, ``/static/…`` its script and style (shipped in the package: no CDN, the machines
that run DUCF may have no internet), ``/api/state`` the feed's state as JSON, ``/api/geometry`` the lane
table the page draws with, and ``/ws``, a websocket that pushes the state whenever it changed, at most
``push_hz`` times a second. One state is built per push and shared by every open page.
"""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path

from starlette.applications import Starlette
from starlette.responses import FileResponse, JSONResponse
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from deploy.dashboard.feed import Feed

log = logging.getLogger("ducf.dashboard")
STATIC = Path(__file__).with_name("static")


def geometry() -> dict:
    """Each lane's plane coordinates as x = ax·position + bx·offset, y = ay·position + by·offset, from the
    vehicle interactor's own table (vehicle_interactor/geometry.py), so the page draws what is simulated."""
    import numpy as np

    from vehicle_interactor import LANE_NAMES, N_LANES, lane_xy

    lanes = np.arange(N_LANES)
    ax, ay = lane_xy(lanes, np.ones(N_LANES), 0.0)
    bx, by = lane_xy(lanes, np.zeros(N_LANES), 1.0)
    return {"lanes": [{"name": LANE_NAMES[i], "ax": float(ax[i]), "ay": float(ay[i]), "bx": float(bx[i]), "by": float(by[i])}
                      for i in range(N_LANES)]}


def make_app(feed: Feed, push_hz: float = 4.0) -> Starlette:
    """The app; the feed must be attached to a session by whoever runs it (see `deploy.dashboard.cli`)."""
    shapes = geometry()
    latest = {"version": -1, "text": "{}"}

    def state_text() -> str:
        """The state as JSON text, rebuilt only when the feed changed since the last build."""
        if feed.version != latest["version"]:
            latest["version"] = feed.version
            latest["text"] = json.dumps(feed.state())
        return latest["text"]

    async def index(_request):
        return FileResponse(STATIC / "index.html")

    async def api_state(_request):
        return JSONResponse(json.loads(state_text()))

    async def api_geometry(_request):
        return JSONResponse(shapes)

    async def live(ws: WebSocket) -> None:
        """Push the state when it changed; a page that closes is noticed at once (not at the next change),
        so a quiet feed does not keep the handlers of closed pages running."""
        await ws.accept()
        closed = asyncio.Event()

        async def until_closed() -> None:
            try:
                while (await ws.receive())["type"] != "websocket.disconnect":
                    pass  # the page sends nothing; anything it does send is ignored
            finally:
                closed.set()

        watcher = asyncio.create_task(until_closed())
        sent = None
        try:
            while not closed.is_set():
                version = feed.version
                if version != sent:
                    await ws.send_text(state_text())
                    sent = version
                try:
                    await asyncio.wait_for(closed.wait(), 1.0 / push_hz)
                except asyncio.TimeoutError:
                    pass
        except (WebSocketDisconnect, RuntimeError, ConnectionError):
            pass  # the page went away mid-send
        finally:
            watcher.cancel()

    return Starlette(routes=[
        Route("/", index),
        Route("/api/state", api_state),
        Route("/api/geometry", api_geometry),
        WebSocketRoute("/ws", live),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ])
