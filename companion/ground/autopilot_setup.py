"""Set an autopilot's parameters as a careful operator would before a flight (ground tool).

The SITL loops call :func:`configure` once per vehicle *before* its companion starts: the companion
itself only audits these parameters (and refuses to fly on unsafe ones) unless its config says
``failsafe.set_autopilot_params = true``.

:data:`OPERATOR_PARAMS` holds, per autopilot, what this project's SITL flights use: the offboard-loss
failsafe holds (PX4) or lands (ArduPilot) a vehicle whose companion went silent, within bounded times,
and ArduPilot's attitude-target thrust means thrust. README "Deployment" lists the same values.

``configure(url, sysid, params, autopilot)`` listens on ``url`` (``udpin:HOST:PORT``, where the vehicle
sends its API link, or ``tcp:HOST:PORT``), waits for the vehicle's heartbeat, sets each parameter with
PARAM_SET and waits for the autopilot's echo of the new value. Raises ``SetupError`` naming the
parameter that did not take.
"""
from __future__ import annotations

import logging
import math
import struct
import time
from typing import Mapping

from pymavlink import mavutil

log = logging.getLogger(__name__)

OPERATOR_PARAMS: dict[str, dict[str, float]] = {
    # PX4: offboard loss after 1 s -> Hold (5); never Return through the formation
    "px4": {"COM_OBL_RC_ACT": 5.0, "COM_OF_LOSS_T": 1.0},
    # ArduCopter: heartbeat loss of the companion (MAV_GCS_SYSID = its sysid) -> Land after 2 s; the
    # last attitude target is flown for at most GUID_TIMEOUT; GUID_OPTIONS bit 3: thrust means thrust
    "ardupilot": {"FS_GCS_ENABLE": 5.0, "FS_GCS_TIMEOUT": 2.0, "GUID_TIMEOUT": 1.0, "GUID_OPTIONS": 8.0},
}

_INT_TYPES = (mavutil.mavlink.MAV_PARAM_TYPE_INT8, mavutil.mavlink.MAV_PARAM_TYPE_INT16,
              mavutil.mavlink.MAV_PARAM_TYPE_INT32, mavutil.mavlink.MAV_PARAM_TYPE_UINT8,
              mavutil.mavlink.MAV_PARAM_TYPE_UINT16, mavutil.mavlink.MAV_PARAM_TYPE_UINT32)


class SetupError(RuntimeError):
    """A parameter could not be set (the message names it)."""


def operator_params(autopilot: str, companion_sysid: int) -> dict[str, float]:
    """The parameters a careful operator sets on ``autopilot`` for a companion with ``companion_sysid``."""
    p = dict(OPERATOR_PARAMS[autopilot])
    if autopilot == "ardupilot":
        p["MAV_GCS_SYSID"] = float(companion_sysid)
    return p


def _decode(raw: float, ptype: int, bytewise: bool) -> float:
    if bytewise and ptype in _INT_TYPES:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)


def _encode(value: float, ptype: int, bytewise: bool) -> float:
    if bytewise and ptype in _INT_TYPES:
        return struct.unpack("<f", struct.pack("<i", int(round(value))))[0]
    return float(value)


def configure(url: str, sysid: int, params: Mapping[str, float], autopilot: str = "px4",
              timeout_s: float = 60.0, source_system: int = 250) -> dict[str, float]:
    """Set ``params`` on vehicle ``sysid`` reached at ``url``; returns the values read back."""
    bytewise = autopilot == "px4"
    m = mavutil.mavlink_connection(url, source_system=source_system, source_component=190)
    out: dict[str, float] = {}
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if hb is not None and hb.get_srcSystem() == sysid and hb.get_srcComponent() == 1:
                break
            if time.monotonic() > deadline:
                raise SetupError(f"no heartbeat from system {sysid} on {url} within {timeout_s:g} s")
        for name, value in params.items():
            ptype = None
            for _ in range(5):    # learn the type first (PX4 encodes integers bytewise)
                m.mav.param_request_read_send(sysid, 1, name.encode(), -1)
                pv = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0,
                                  condition=f"PARAM_VALUE.param_id == '{name}'")
                if pv is not None:
                    ptype = pv.param_type
                    break
            if ptype is None:
                raise SetupError(f"{name}: no such parameter on system {sysid} (no answer)")
            for _ in range(5):
                m.mav.param_set_send(sysid, 1, name.encode(), _encode(value, ptype, bytewise), ptype)
                pv = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0,
                                  condition=f"PARAM_VALUE.param_id == '{name}'")
                if pv is not None and math.isclose(_decode(pv.param_value, pv.param_type, bytewise), value,
                                                   rel_tol=1e-5, abs_tol=1e-6):
                    out[name] = float(value)
                    break
            else:
                raise SetupError(f"{name}: system {sysid} did not take the value {value:g}")
            log.info("system %d: %s = %g", sysid, name, value)
    finally:
        m.close()
    return out
