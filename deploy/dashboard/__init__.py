"""`ducf dashboard`: a live web page of one DUCF deployment — intersections, federation, traffic, nodes.

The feed (`feed.py`) is a Zenoh client of the deployment's router; the server (`server.py`) is a
Starlette app run by uvicorn on 127.0.0.1; the page (`static/`) draws with canvas in plain JavaScript.
"""
