"""Fault injection only when asked, and only in a simulation.

A scenario's ``[[fault]]`` tables (e.g. ``{ vehicle = "f2", kind = "stop", at_s = 6.0 }``) make a vehicle
deliberately misbehave. They exist to test the fleet in the simulator, so the deployed service refuses
them unless both hold:

1. it was started with the explicit flag ``--inject-faults`` (``python -m companion --config F
   --inject-faults``; the SITL driver ``companion/ground/sitl.py`` passes it), and
2. its fleet file declares ``[fleet] simulated = true``, which ``config.fleet_configs_for_scenario``
   writes for SITL runs. A simulated fleet must talk MAVLink over UDP to a loopback address
   (``127.0.0.0/8``, ``localhost``, ``::1``) or to an address of the network-test block ``198.18.0.0/15``
   (RFC 2544: reserved for test labs, never routed; the multi-host SITL's network namespaces use it). A
   serial port or any other address is refused at load, so a field config cannot be marked simulated by
   mistake.

Without the flag, a scenario with faults is refused at start (exit 2, before any socket opens); the flag
on a fleet that is not simulated is refused as well. Use :func:`check_fault_injection` (the entry point)
and :func:`check_simulated_link` (the config loader). Both are pure and raise ``ConfigError``.
"""
from __future__ import annotations

import ipaddress

from companion.onboard.endpoint import parse_url

INJECT_FLAG = "--inject-faults"
#: RFC 2544's block for network tests: never routed, so never a real vehicle's address
TEST_NETWORK = ipaddress.ip_network("198.18.0.0/15")


def _is_simulator_host(host: str) -> bool:
    if host.lower() == "localhost":
        return True
    try:
        ip = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        return False
    return ip.is_loopback or (ip.version == 4 and ip in TEST_NETWORK)


def check_simulated_link(url: str, fleet_file: str, url_origin=None) -> None:
    """Refuse ``[fleet] simulated = true`` with a MAVLink link that can reach a real vehicle.

    Parameters
    ----------
    url : str
        The vehicle's ``mavlink.url``.
    fleet_file : str
        The fleet file as shown in messages (it holds ``simulated``).
    url_origin : optional
        Where ``mavlink.url`` was set (``.file``, ``.key``), for the message.
    """
    from companion.onboard.config import ConfigError

    kind, host, _ = parse_url(url)
    if kind != "serial" and _is_simulator_host(host):
        return
    where = f" ({url_origin.key} in {url_origin.file})" if url_origin is not None else ""
    raise ConfigError(f"{fleet_file}: fleet.simulated: a simulated fleet flies a simulator on this computer, "
                      f"but mavlink.url = {url!r}{where} can reach a real autopilot; fix: remove "
                      "simulated = true from a field fleet, or use a udpin:/udpout: address on 127.0.0.1 (or in 198.18.0.0/15 "
                      "for a multi-host SITL)")


def check_fault_injection(cfg, sc, inject_faults: bool) -> None:
    """Refuse ``[[fault]]`` entries without ``--inject-faults``, and the flag outside a simulated fleet.

    Parameters
    ----------
    cfg : VehicleConfig
    sc : Scenario
        The scenario the service flies (``cfg.scenario_path``).
    inject_faults : bool
        Whether the service was started with ``--inject-faults``.
    """
    from companion.onboard.config import ConfigError, _show

    if inject_faults and not cfg.simulated:
        fleet_file = _show(cfg.files[1]) if len(cfg.files) > 1 else "the fleet file"
        raise ConfigError(f"{fleet_file}: fleet.simulated: {INJECT_FLAG} was given but this fleet is not a "
                          "simulated one (faults are never injected into real vehicles); fix: start the "
                          f"service without {INJECT_FLAG}, or fly a SITL fleet written by the SITL driver "
                          "([fleet] simulated = true)")
    if sc.faults and not inject_faults:
        what = ", ".join(f"{f.vehicle} {f.kind.value} at {f.at_s:g} s" for f in sc.faults)
        raise ConfigError(f"{_show(cfg.scenario_path)}: fault: the scenario injects {len(sc.faults)} fault(s) "
                          f"({what}) and the service was started without {INJECT_FLAG}; fix: remove the "
                          "[[fault]] tables from the scenario this fleet flies, or, in a SITL run, pass "
                          f"{INJECT_FLAG}")
