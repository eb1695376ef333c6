"""Zenoh security pieces without I/O on the network: endpoint syntax, TLS file checks, the access-control
document, and the replay/far-future filter of received messages.

- ``endpoint_problem(ep, listen)`` says what is wrong with a Zenoh endpoint string (``None`` if nothing),
  so that the config loader refuses ``tcp/notanip``, port 99999 or an unknown protocol before any
  session opens.
- ``tls_file_problems(ca, cert, key, name, now_unix_s)`` reads and checks the PEM files of mutual TLS:
  parseable, key matching the certificate, certificate issued by the CA, valid at ``now_unix_s``, common
  name equal to the vehicle name. It returns ``(key, problem, fix)`` tuples for the config loader.
- ``access_control(fleet, members, readers)`` builds Zenoh's ``access_control`` document: each member
  (by certificate common name) may put and declare a liveliness token only under
  ``formation/<fleet>/<its name>/**``; members and readers may subscribe (data and liveliness) to
  ``formation/<fleet>/**``; readers may put nothing. Everything else is denied.
- ``ReplayGuard`` keeps, per sender and kind, the last accepted publication sequence number and vehicle
  time, and classifies every new message as accepted, replayed (sequence not above the last, or time
  older than the last) or future (vehicle time more than ``max_future_s`` ahead of ours). Pure: time is
  an argument.

See docs/ZENOH.md for the Zenoh facts these rely on.
"""
from __future__ import annotations

import enum
import ipaddress
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

PROTOCOLS = ("tcp", "udp", "tls", "quic", "unixsock-stream")
TLS_PROTOCOLS = ("tls", "quic")
_HOST_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")


def endpoint_problem(ep: str, listen: bool) -> str | None:
    """What is wrong with Zenoh endpoint ``ep`` (``None``: nothing).

    Accepted: ``<proto>/<host>:<port>`` for tcp, udp, tls and quic, where host is an IPv4 address, a
    bracketed IPv6 address or a DNS name, and port 1-65535 (0 allowed when listening: any free port);
    ``unixsock-stream/<path>``. Zenoh's ``?metadata`` and ``#config`` suffixes are allowed.
    """
    if not isinstance(ep, str) or "/" not in ep:
        return f"{ep!r} is not <protocol>/<address>"
    proto, _, addr = ep.partition("/")
    if proto not in PROTOCOLS:
        return f"{ep!r}: unknown protocol {proto!r} (this companion speaks {', '.join(PROTOCOLS)})"
    addr = addr.split("#", 1)[0].split("?", 1)[0]
    if proto == "unixsock-stream":
        return None if addr and not addr.endswith("/") else f"{ep!r}: expected unixsock-stream/<socket path>"
    host, sep, port = addr.rpartition(":")
    if not sep or not host:
        return f"{ep!r}: expected {proto}/<host>:<port>"
    if not port.isdigit():
        return f"{ep!r}: port {port!r} is not a number"
    p = int(port)
    if p > 65535 or (p == 0 and not listen):
        return f"{ep!r}: port {p} is outside {0 if listen else 1}-65535"
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            return f"{ep!r}: {host} is not an IPv6 address"
        return None
    if re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            return f"{ep!r}: {host} is not an IPv4 address"
        return None
    if len(host) > 253 or not all(_HOST_LABEL.fullmatch(x) for x in host.split(".")):
        return f"{ep!r}: {host!r} is neither an IP address nor a host name"
    return None


# ----------------------------------------------------------------------------------------------------
# TLS files


def _read(path: Path) -> tuple[bytes | None, str | None]:
    try:
        return path.read_bytes(), None
    except FileNotFoundError:
        return None, "does not exist"
    except IsADirectoryError:
        return None, "is a directory"
    except OSError as exc:
        return None, f"cannot be read ({exc.strerror or exc})"


def tls_file_problems(ca: Path, cert: Path, key: Path, name: str, now_unix_s: float,
                      show=str) -> list[tuple[str, str, str]]:
    """Check the mutual-TLS files of vehicle (or monitor) ``name``.

    Parameters
    ----------
    ca, cert, key : Path
        The fleet CA certificate, this member's certificate and its private key (PEM).
    name : str
        The expected certificate common name.
    now_unix_s : float
        Time at which the certificates must be valid (unix s).
    show : callable
        Formats a path for the messages.

    Returns
    -------
    list of (key, problem, fix)
        ``key`` is ``"tls_ca"``, ``"tls_cert"`` or ``"tls_key"``; empty when everything is good.
    """
    import datetime as dt

    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec, ed25519, padding, rsa

    gen = "create them with: python -m companion.ground.certs --out DIR --fleet FLEET --vehicles ..."
    out: list[tuple[str, str, str]] = []
    raw = {}
    for k, p in (("tls_ca", ca), ("tls_cert", cert), ("tls_key", key)):
        data, err = _read(p)
        if err:
            out.append((k, f"{show(p)} {err}", f"give the path of a readable PEM file ({gen})"))
        raw[k] = data
    if out:
        return out
    try:
        ca_cert = x509.load_pem_x509_certificate(raw["tls_ca"])
    except ValueError:
        return [("tls_ca", f"{show(ca)} is not a PEM certificate", f"give the fleet CA's ca.pem ({gen})")]
    try:
        crt = x509.load_pem_x509_certificate(raw["tls_cert"])
    except ValueError:
        return [("tls_cert", f"{show(cert)} is not a PEM certificate", f"give this vehicle's <name>.pem ({gen})")]
    try:
        pkey = serialization.load_pem_private_key(raw["tls_key"], password=None)
    except (ValueError, TypeError) as exc:
        why = "is encrypted" if isinstance(exc, TypeError) else "is not a PEM private key"
        return [("tls_key", f"{show(key)} {why}", f"give this vehicle's unencrypted <name>.key ({gen})")]
    now = dt.datetime.fromtimestamp(now_unix_s, dt.timezone.utc)
    for k, c, p in (("tls_ca", ca_cert, ca), ("tls_cert", crt, cert)):
        if not (c.not_valid_before_utc <= now <= c.not_valid_after_utc):
            out.append((k, f"{show(p)} is valid only from {c.not_valid_before_utc:%Y-%m-%d} to "
                           f"{c.not_valid_after_utc:%Y-%m-%d %H:%M} UTC (check the clock too)",
                        f"issue new certificates ({gen})"))
    if pkey.public_key().public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo) != \
            crt.public_key().public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo):
        out.append(("tls_key", f"{show(key)} is not the private key of {show(cert)}",
                    "give the .key file written together with that certificate"))
    try:
        pub = ca_cert.public_key()
        if isinstance(pub, ec.EllipticCurvePublicKey):
            pub.verify(crt.signature, crt.tbs_certificate_bytes, ec.ECDSA(crt.signature_hash_algorithm))
        elif isinstance(pub, rsa.RSAPublicKey):
            pub.verify(crt.signature, crt.tbs_certificate_bytes, padding.PKCS1v15(), crt.signature_hash_algorithm)
        elif isinstance(pub, ed25519.Ed25519PublicKey):
            pub.verify(crt.signature, crt.tbs_certificate_bytes)
        else:
            raise InvalidSignature
        if crt.issuer != ca_cert.subject:
            raise InvalidSignature
    except InvalidSignature:
        out.append(("tls_cert", f"{show(cert)} was not issued by the CA {show(ca)}",
                    "use the certificates of one fleet CA (same certs --out directory)"))
    cns = [a.value for a in crt.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)]
    if cns != [name]:
        out.append(("tls_cert", f"{show(cert)} is for {', '.join(map(repr, cns)) or 'no common name'}, "
                                f"not {name!r}", f"give {name}'s own certificate ({name}.pem)"))
    return out


# ----------------------------------------------------------------------------------------------------
# access control

# what a subscriber (data or liveliness) sends towards publishers: members and readers may do it
_READ = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_WRITE = ["put", "delete", "liveliness_token"]


def access_control(fleet: str, members: Sequence[str], readers: Sequence[str] = ("monitor",)) -> dict:
    """Zenoh's ``access_control`` document for a member of ``fleet``.

    Ingress (what a remote node may send us): member ``m`` (certificate CN ``m``) may put, delete and
    declare liveliness tokens on ``formation/<fleet>/m/**`` only; every member and reader may declare
    subscribers, liveliness subscribers and liveliness queries on ``formation/<fleet>/**`` (without
    that, a publisher never learns that anyone listens). Egress (what we send to them): data, tokens,
    declarations and replies on ``formation/<fleet>/**``. Default: deny (other keys, strangers).
    """
    root = f"formation/{fleet}"
    rules = [
        {"id": "read_fleet", "messages": _READ, "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{root}/**"]},
        {"id": "send_fleet", "messages": [*_WRITE, *_READ, "reply"], "flows": ["egress"], "permission": "allow",
         "key_exprs": [f"{root}/**"]},
    ]
    subjects, policies = [], []
    for m in members:
        rules.append({"id": f"own_{m}", "messages": _WRITE, "flows": ["ingress"], "permission": "allow",
                      "key_exprs": [f"{root}/{m}/**"]})
        subjects.append({"id": f"member_{m}", "cert_common_names": [m]})
        policies.append({"id": f"member_{m}", "rules": ["read_fleet", "send_fleet", f"own_{m}"],
                         "subjects": [f"member_{m}"]})
    for r in readers:
        subjects.append({"id": f"reader_{r}", "cert_common_names": [r]})
        policies.append({"id": f"reader_{r}", "rules": ["read_fleet", "send_fleet"], "subjects": [f"reader_{r}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ----------------------------------------------------------------------------------------------------
# replay / far-future filter


class Verdict(enum.Enum):
    ACCEPT = "accept"
    REPLAYED = "replayed"    # sequence number not above the last accepted one, or older vehicle time
    FUTURE = "future"        # vehicle time too far ahead of ours (out of range)


@dataclass(frozen=True)
class _Last:
    seq: int
    t_s: float


class ReplayGuard:
    """Per (sender, kind): the last accepted ``(pub_seq, t_s)``; not thread-safe (the bus holds a lock).

    Parameters
    ----------
    max_future_s : float
        A message whose vehicle time ``t_s`` exceeds our vehicle time by more than this is ``FUTURE``.
    """

    def __init__(self, max_future_s: float):
        self.max_future_s = float(max_future_s)
        self._last: dict[tuple[str, object], _Last] = {}

    def check(self, sender: str, kind: object, seq: int, t_s: float, own_vehicle_t_s: float | None) -> Verdict:
        """Classify a message and remember it when accepted. ``own_vehicle_t_s``: our vehicle time now
        (unix s), None when not known yet (then only the order is checked)."""
        if own_vehicle_t_s is not None and t_s > own_vehicle_t_s + self.max_future_s:
            return Verdict.FUTURE
        last = self._last.get((sender, kind))
        if last is not None and (seq <= last.seq or t_s < last.t_s):
            return Verdict.REPLAYED
        self._last[(sender, kind)] = _Last(seq, t_s)
        return Verdict.ACCEPT

    def forget(self, sender: str, kinds: Iterable[object]) -> None:
        """Start afresh for ``sender`` (its session ended: a restarted process counts from 1 again)."""
        for k in kinds:
            self._last.pop((sender, k), None)
