"""The monitor's live web view: a stdlib HTTP server in a thread, a static page polling JSON at ~5 Hz.

Routes
------
``/``                  ``static/monitor.html`` (top-down x-y and side x-alt SVG views + the status table)
``/monitor.js``        the page's script
``/api/snapshot``      ``payload(...)`` as JSON (no caching)

The server binds 127.0.0.1 by default and serves only these files. ``payload`` is pure: the snapshot,
the trails and the scenario's obstacles in the config frame ``[x_north_m, y_east_m, alt_up_m]``.
"""
from __future__ import annotations

import json
import logging
import math
import threading
from dataclasses import asdict
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from companion.core.frames import ned_to_cfg

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent / "static"
_FILES = {"/": ("monitor.html", "text/html; charset=utf-8"),
          "/index.html": ("monitor.html", "text/html; charset=utf-8"),
          "/monitor.js": ("monitor.js", "application/javascript; charset=utf-8")}


def obstacles_cfg(scenario) -> list[dict[str, Any]]:
    """The scenario's boxes as ``{name, min, max, known_to_leader}`` in the config frame."""
    out = []
    if scenario is None:
        return out
    for b in scenario.obstacles:
        lo, hi = ned_to_cfg(np.asarray(b.lo_ned_m)), ned_to_cfg(np.asarray(b.hi_ned_m))
        out.append({"name": b.name, "min": [float(v) for v in np.minimum(lo, hi)],
                    "max": [float(v) for v in np.maximum(lo, hi)], "known_to_leader": bool(b.known_to_leader)})
    return out


def _clean(x):
    """JSON has no NaN/inf: replace them with None, recursively."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def payload(snap, trails: Mapping[str, Sequence[Sequence[float]]], scenario=None, stats=None) -> dict[str, Any]:
    """The ``/api/snapshot`` document: ``Snapshot.to_json()`` plus ``trail`` per vehicle (config-frame
    points, oldest first), ``obstacles`` and ``bus`` counters."""
    doc = snap.to_json()
    for v in doc["vehicles"]:
        v["trail"] = [list(p) for p in trails.get(v["name"], ())]
    doc["obstacles"] = obstacles_cfg(scenario)
    doc["scenario"] = None if scenario is None else scenario.name
    doc["bus"] = None if stats is None else asdict(stats)
    return _clean(doc)


class WebView:
    """Serve the page and ``get_payload()`` (called per request, from the server's threads).

    ``port=0`` picks a free port (see ``port`` after ``start()``).
    """

    def __init__(self, get_payload: Callable[[], dict[str, Any]], host: str = "127.0.0.1", port: int = 0):
        self._get_payload = get_payload
        self._host, self._port = host, port
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        if self._server is None:
            raise RuntimeError("web view not started")
        return self._server.server_address[1]

    def start(self) -> "WebView":
        get_payload = self._get_payload

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, fmt, *a):  # route the server's access log through logging
                log.debug("%s " + fmt, self.address_string(), *a)

            def _send(self, code: int, body: bytes, ctype: str):
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self):  # noqa: N802 - http.server's naming
                path = self.path.split("?", 1)[0]
                try:
                    if path == "/api/snapshot":
                        body = json.dumps(get_payload(), allow_nan=False).encode()
                        self._send(200, body, "application/json")
                    elif path in _FILES:
                        fname, ctype = _FILES[path]
                        self._send(200, (STATIC_DIR / fname).read_bytes(), ctype)
                    else:
                        self._send(404, b"not found\n", "text/plain")
                except (BrokenPipeError, ConnectionResetError):
                    pass
                except Exception:  # noqa: BLE001 - one bad request must not kill the server thread
                    log.exception("web view request %s failed", path)
                    try:
                        self._send(500, b"internal error\n", "text/plain")
                    except OSError:
                        pass

        self._server = ThreadingHTTPServer((self._host, self._port), Handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="monitor-web", daemon=True)
        self._thread.start()
        log.info("web view on http://%s:%d/", self._host, self.port)
        return self

    def stop(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.shutdown()
            server.server_close()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def __enter__(self) -> "WebView":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
