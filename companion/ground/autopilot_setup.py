"""Set an autopilot's parameters as a careful operator would before a flight (ground tool).

The SITL loops call :func:`configure` once per vehicle *before* its companion starts: the companion
itself only audits these parameters (and refuses to fly on unsafe ones) unless its config says
``failsafe.set_autopilot_params = true``.

:data:`OPERATOR_PARAMS` holds, per autopilot, what this project's SITL flights use: the offboard-loss
failsafe lands a vehicle whose companion went silent (PX4 and ArduPilot alike), within bounded times,
and ArduPilot's attitude-target thrust means thrust. README "Deployment" lists the same values.

``configure(url, sysid, params, autopilot)`` listens on ``url`` (``udpin:HOST:PORT``, where the vehicle
sends its API link, or ``tcp:HOST:PORT``), waits for the vehicle's heartbeat, sets each parameter with
PARAM_SET and waits for the autopilot's echo of the new value. Raises ``SetupError`` naming the
parameter that did not take. ``signing_key`` (the vehicle's 32-byte MAVLink 2 key) signs what it sends,
for an autopilot that drops unsigned frames.

The same as a command, for a vehicle reached from another network namespace (the multi-host SITL):
``python -m companion.ground.autopilot_setup --url URL --sysid N [--autopilot px4|ardupilot]
[--companion-sysid N] [--signing-key FILE]`` (exit 0 when every parameter took, 1 otherwise).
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
    # PX4: offboard loss after 1 s -> Land (4), as ArduCopter below: the vehicle ends on the ground where
    # its peers model it (straight down), needs no operator, and never Returns through the formation
    "px4": {"COM_OBL_RC_ACT": 4.0, "COM_OF_LOSS_T": 1.0},
    # ArduCopter: heartbeat loss of the companion (MAV_GCS_SYSID = its sysid) -> Land after 2 s; the
    # last attitude target is flown for at most GUID_TIMEOUT; GUID_OPTIONS bit 3: thrust means thrust;
    # FS_OPTIONS 0: the failsafe acts in every mode (the default 16 does nothing in BRAKE, through which
    # the companion leaves control)
    "ardupilot": {"FS_GCS_ENABLE": 5.0, "FS_GCS_TIMEOUT": 2.0, "GUID_TIMEOUT": 1.0, "GUID_OPTIONS": 8.0,
                  "FS_OPTIONS": 0.0},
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
              timeout_s: float = 60.0, source_system: int = 250, signing_key: bytes | None = None) -> dict[str, float]:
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
        if signing_key is not None:
            # only now: pymavlink replaces its encoder when the first MAVLink 2 frame arrives (losing its keys)
            from mavsign import enable_signing

            enable_signing(m.mav, signing_key, 0, time.time())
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


def main(argv: list[str] | None = None) -> int:
    """The command line (see the module docstring)."""
    import argparse
    import sys

    p = argparse.ArgumentParser(prog="python -m companion.ground.autopilot_setup",
                                description="Set an autopilot's failsafe parameters as a careful operator would.")
    p.add_argument("--url", required=True, help="udpin:HOST:PORT where the vehicle sends, or tcp:HOST:PORT")
    p.add_argument("--sysid", type=int, required=True, help="the vehicle's MAVLink system id")
    p.add_argument("--autopilot", choices=sorted(OPERATOR_PARAMS), default="px4")
    p.add_argument("--companion-sysid", type=int, default=None, help="the companion's system id (default: --sysid)")
    p.add_argument("--signing-key", default=None, help="the vehicle's MAVLink 2 signing key file")
    p.add_argument("--timeout", type=float, default=60.0, help="wait for the heartbeat this long, s")
    a = p.parse_args(argv)
    key = None
    if a.signing_key is not None:
        from mavsign import read_key

        key = read_key(a.signing_key)
    comp = a.companion_sysid if a.companion_sysid is not None else a.sysid
    try:
        configure(a.url, a.sysid, operator_params(a.autopilot, comp), a.autopilot, a.timeout, signing_key=key)
    except SetupError as exc:
        print(f"autopilot_setup: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
