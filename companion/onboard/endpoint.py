"""Where the autopilot is: parsing of the ``mavlink.url`` setting, without opening anything.

Shared by the config validator (which must refuse a bad address before any socket opens) and the
MAVLink link (which opens it).
"""
from __future__ import annotations

import ipaddress
import socket


def parse_url(url: str, baud: int | None = None) -> tuple[str, str, int]:
    """Where the autopilot is: ``("udpin"|"udpout"|"tcp", host, port)`` or ``("serial", device, baud)``.

    ``udpin:HOST:PORT`` (listen, answer the vehicle's address), ``udpout:HOST:PORT`` (send there),
    ``tcp:HOST:PORT`` (connect to a TCP server: ArduPilot SITL serves MAVLink on 5760 + 10 i),
    ``serial:/dev/ttyX:BAUD`` or a bare device path ``/dev/ttyX`` (baud from ``baud``, default 57600).
    """
    if url.startswith("tcp:"):
        host, _, port = url[len("tcp:"):].lstrip("/").rpartition(":")
        if host and port.isdigit() and 0 < int(port) <= 65535:
            return "tcp", host, int(port)
        raise ValueError(f"MAVLink url {url!r}: expected tcp:HOST:PORT")
    for prefix in ("udpin:", "udpout:", "udp:"):
        if url.startswith(prefix):
            rest = url[len(prefix):].lstrip("/")
            host, _, port = rest.rpartition(":")
            try:
                p = int(port)
            except ValueError:
                break
            if not (0 <= p <= 65535) or not host:
                break
            return ("udpout" if prefix == "udpout:" else "udpin"), host, p
    if url.startswith("serial:") or url.startswith("/dev/"):
        rest = url[len("serial:"):] if url.startswith("serial:") else url
        dev, _, b = rest.rpartition(":") if rest.count(":") else (rest, "", "")
        try:
            rate = int(b) if b else int(baud or 57600)
        except ValueError:
            rate = -1
        if dev.startswith("/") and rate > 0:
            return "serial", dev, rate
    raise ValueError(f"MAVLink url {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, serial:/dev/X:BAUD or /dev/X")


def check_udp_host(kind: str, host: str, port: int) -> str | None:
    """Why a UDP (or ``tcp:``) address cannot work (None when it can), without opening a socket.

    The host must be an IPv4 address (``999.1.1.1`` is not one) or a name that resolves to one; the
    port must be 1..65535 (0 would make the companion listen on a port the autopilot cannot know, or
    send nowhere). Name resolution may ask the system resolver; nothing is bound or sent.
    """
    if not 1 <= port <= 65535:
        return f"port {port} is not 1..65535"
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        ip = None
    if ip is not None:
        if ip.version != 4:
            return f"{host} is an IPv6 address (only IPv4 is supported)"
        if kind in ("udpout", "tcp") and (ip.is_unspecified or ip.is_multicast):
            return f"{host} is not an address a {'datagram can be sent' if kind == 'udpout' else 'connection can go'} to"
        return None
    if all(c.isdigit() or c == "." for c in host):
        return f"{host!r} is not a valid IPv4 address"
    try:
        socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as exc:
        return f"the host name {host!r} does not resolve ({exc})"
    return None


def parse_endpoint(text: str) -> tuple[str, int]:
    """``"HOST:PORT"`` (the autopilot's UDP address) -> ``(host, port)``; ValueError with the reason."""
    host, _, port = str(text).rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"{text!r} is not HOST:PORT") from None
    if not host:
        raise ValueError(f"{text!r} is not HOST:PORT")
    problem = check_udp_host("udpout", host, p)
    if problem:
        raise ValueError(problem)
    return host, p


def local_address_problem(kind: str, host: str) -> str | None:
    """For ``udpin``: why ``host`` is not an address of this computer (None when it is, or for other kinds).

    Binds a throwaway socket to ``(host, 0)`` (an ephemeral port: the configured port is not held, nothing
    is sent) and closes it at once. Kept out of config loading so that a field config can be checked on
    another computer; the companion calls it at start-up, before its Zenoh session or MAVLink link opens.
    """
    if kind != "udpin":
        return None
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((host, 0))
    except OSError as exc:
        return f"cannot listen on {host} ({exc.strerror or exc}): it is not an address of this computer"
    finally:
        s.close()
    return None
