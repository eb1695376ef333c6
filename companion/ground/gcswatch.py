"""A ground station's view of the fleet: armed flags and landed states from each vehicle's GCS link.

The SITL driver asks the simulator for a GCS link (``python -m sim --gcs-port P``) and listens there, as a
ground-control station would, so it can tell when every vehicle is on the ground and disarmed — also the
vehicles whose companion died and whose autopilot is flying its own failsafe home.
"""
from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mav


@dataclass
class VehicleView:
    armed: bool = False
    landed_state: int = 0           # MAV_LANDED_STATE (0 = unknown)
    custom_mode: int = 0
    last_heartbeat_s: float = -1.0


class GcsWatch:
    """Listens on ``sock`` (a bound UDP socket) and keeps the latest view of every system id heard."""

    def __init__(self, sock: socket.socket, clock=time.monotonic):
        self._sock = sock
        self._sock.settimeout(0.2)
        self._clock = clock
        self._mav = mav.MAVLink(None)
        self._mav.robust_parsing = True
        self._lock = threading.Lock()
        self.views: dict[int, VehicleView] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gcs-watch", daemon=True)

    @property
    def port(self) -> int:
        return self._sock.getsockname()[1]

    def start(self) -> "GcsWatch":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sock.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self._sock.recvfrom(65535)
            except (socket.timeout, OSError):
                continue
            try:
                msgs = self._mav.parse_buffer(data) or []
            except Exception:   # noqa: BLE001 - a ground tool: a bad datagram is skipped
                continue
            for m in msgs:
                self._on(m)

    def _on(self, m) -> None:
        sysid, kind = m.get_srcSystem(), m.get_type()
        with self._lock:
            v = self.views.setdefault(sysid, VehicleView())
            if kind == "HEARTBEAT" and m.get_srcComponent() == 1:
                v.armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                v.custom_mode = m.custom_mode
                v.last_heartbeat_s = self._clock()
            elif kind == "EXTENDED_SYS_STATE":
                v.landed_state = m.landed_state

    def all_disarmed(self, sysids) -> bool:
        """Every one of ``sysids`` heard within the last 3 s and disarmed."""
        now = self._clock()
        with self._lock:
            return all(s in self.views and not self.views[s].armed and now - self.views[s].last_heartbeat_s < 3.0
                       for s in sysids)

    def wait_all_disarmed(self, sysids, timeout_s: float) -> bool:
        deadline = self._clock() + timeout_s
        while self._clock() < deadline:
            if self.all_disarmed(sysids):
                return True
            time.sleep(0.2)
        return self.all_disarmed(sysids)
