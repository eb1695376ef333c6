"""Where the autopilot is: parsing of the ``mavlink.url`` setting, without opening anything.

Shared by the config validator (which must refuse a bad address before any socket opens) and the
MAVLink link (which opens it).
"""
from __future__ import annotations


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
