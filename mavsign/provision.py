"""Give an autopilot its signing key with SETUP_SIGNING (message 256), then check that it signs.

``python -m mavsign provision --url CONNECTION --sysid N KEYFILE`` opens a pymavlink connection
(``/dev/ttyACM0``, ``udpout:HOST:PORT``, ``udpin:HOST:PORT``), waits for the autopilot's HEARTBEAT,
sends SETUP_SIGNING with the key and the current timestamp, and waits for a HEARTBEAT signed with the
key. The key travels in clear: use a link nobody else can hear (a USB cable), never a radio.
"""
from __future__ import annotations

import os
import time

from mavsign.sign import enable_signing, setup_signing_fields
from mavsign.verify import Verdict, Verifier


def provision(url: str, sysid: int, key: bytes, timeout_s: float = 10.0, source_system: int = 255,
              source_component: int = 190) -> bool:
    """Send the key to autopilot ``sysid`` (compid 1) on ``url``; True once it answers signed."""
    os.environ.setdefault("MAVLINK20", "1")   # SETUP_SIGNING and signing are MAVLink 2 only
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(url, source_system=source_system, source_component=source_component)
    try:
        deadline = time.monotonic() + timeout_s
        hb = None
        while hb is None and time.monotonic() < deadline:
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if hb is not None and (hb.get_srcSystem() != sysid or hb.get_srcComponent() != 1):
                hb = None
        if hb is None:
            raise TimeoutError(f"no HEARTBEAT from sysid {sysid} compid 1 on {url} in {timeout_s} s")
        secret, ts = setup_signing_fields(key, time.time())
        m.mav.setup_signing_send(sysid, 1, secret, ts)
        enable_signing(m.mav, key, 0, time.time())
        v = Verifier(key)
        while time.monotonic() < deadline:
            msg = m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is not None and msg.get_srcSystem() == sysid and msg.get_srcComponent() == 1:
                if v.verify(msg.get_msgbuf(), time.time()) is Verdict.OK:
                    return True
        return False
    finally:
        m.close()
