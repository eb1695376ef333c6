"""Fleet certificates for mutual TLS on the Zenoh bus: one CA per fleet, one certificate per member.

Usage::

    python -m companion.ground.certs --out DIR --fleet NAME --vehicles leader,f1,f2 [--monitor]
        [--days 365] [--host f1=10.0.0.11 ...] [--force]

(or ``./scripts/certs ...``). ``DIR`` receives:

``ca.pem``
    The fleet CA certificate (public): every member and the monitor trust it (``zenoh.tls_ca``).
``ca.key``
    The CA private key. Only needed to issue more certificates: keep it off the vehicles (offline).
``<vehicle>.pem`` / ``<vehicle>.key``
    A member certificate whose subject common name (CN) is the vehicle name, and its private key
    (``zenoh.tls_cert`` / ``zenoh.tls_key``). Zenoh's access control identifies a member by this CN.
``monitor.pem`` / ``monitor.key``
    With ``--monitor``: the swarm monitor's certificate (CN ``monitor``), which the members' access
    control lets read and nothing else.

Keys are ECDSA P-256 (small, fast handshakes, supported by Zenoh's TLS stack), written as unencrypted
PKCS#8 PEM with mode 0600 (the companion starts unattended). Certificates are X.509 v3 signed with
SHA-256; each member certificate is valid for TLS server and client use, carries the subject alternative
names ``localhost``, ``127.0.0.1`` and the vehicle name, plus any ``--host NAME=ADDR`` (an IP address or
a DNS name the others use to reach it; needed when ``zenoh.tls_verify_name`` is on). Validity: the CA
``--ca-days`` (default 3650), members ``--days`` (default 365). See README "Security".

``make_fleet_certs`` is the library call (used by the SITL driver for every run).
"""
from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from companion.onboard.messages import MessageError, check_name

MONITOR_CN = "monitor"
DEFAULT_DAYS = 365
DEFAULT_CA_DAYS = 3650


@dataclass(frozen=True)
class MemberFiles:
    """Where one member's files are (``cert``/``key``) and the CA certificate they trust."""

    name: str
    ca: Path
    cert: Path
    key: Path


@dataclass(frozen=True)
class FleetCerts:
    """What ``make_fleet_certs`` wrote."""

    fleet: str
    ca: Path
    ca_key: Path
    members: Mapping[str, MemberFiles]
    monitor: MemberFiles | None


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _san(names: Sequence[str]) -> x509.SubjectAlternativeName:
    out: list[x509.GeneralName] = []
    for n in dict.fromkeys(names):  # keep order, drop duplicates
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            out.append(x509.DNSName(n))
    return x509.SubjectAlternativeName(out)


def _member_cert(cn: str, fleet: str, key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate,
                 ca_key: ec.EllipticCurvePrivateKey, hosts: Sequence[str], days: int,
                 now: dt.datetime) -> x509.Certificate:
    subject = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"formation fleet {fleet}"),
                         x509.NameAttribute(NameOID.COMMON_NAME, cn)])
    return (x509.CertificateBuilder()
            .subject_name(subject).issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(_san(["localhost", "127.0.0.1", cn, *hosts]), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))


def make_fleet_certs(out_dir: str | Path, fleet: str, vehicles: Sequence[str], monitor: bool = True,
                     days: int = DEFAULT_DAYS, ca_days: int = DEFAULT_CA_DAYS,
                     hosts: Mapping[str, Sequence[str]] | None = None, force: bool = False,
                     now: dt.datetime | None = None) -> FleetCerts:
    """Create a fleet CA and one certificate per vehicle (and the monitor's) in ``out_dir``.

    Parameters
    ----------
    out_dir : path
        Created if needed (mode 0700).
    fleet : str
        Fleet name (goes into the CA's and the certificates' organisation).
    vehicles : sequence of str
        Vehicle names (certificate CNs; 1-32 of ``[A-Za-z0-9_-]``, not ``monitor``).
    monitor : bool
        Also write ``monitor.pem``/``monitor.key``.
    days, ca_days : int
        Validity of member certificates / of the CA, days (>= 1).
    hosts : mapping, optional
        ``{vehicle: [address, ...]}`` extra subject alternative names.
    force : bool
        Overwrite an existing ``ca.pem`` (else ``FileExistsError``: a new CA invalidates every
        certificate already deployed).
    now : datetime, optional
        Issue time (UTC), default now.

    Raises
    ------
    ValueError
        A bad name, a duplicate, ``monitor`` used as a vehicle name, or a bad validity.
    FileExistsError
        ``ca.pem`` exists and ``force`` is false.
    """
    check_name(fleet)
    names = list(vehicles)
    if not names:
        raise ValueError("at least one vehicle is needed")
    for n in names:
        check_name(n)
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate vehicle names in {names}")
    if MONITOR_CN in names:
        raise ValueError(f"{MONITOR_CN!r} is reserved for the monitor's certificate; rename that vehicle")
    hosts = dict(hosts or {})
    unknown = set(hosts) - set(names) - {MONITOR_CN}
    if unknown:
        raise ValueError(f"--host for unknown vehicle(s) {sorted(unknown)}")
    if days < 1 or ca_days < 1:
        raise ValueError("validity must be at least 1 day")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True, mode=0o700)
    if (out / "ca.pem").exists() and not force:
        raise FileExistsError(f"{out / 'ca.pem'} exists: a new CA would invalidate the deployed certificates; "
                              "use another --out or --force")
    now = now or dt.datetime.now(dt.timezone.utc)
    ca_key = _new_key()
    ca_name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"formation fleet {fleet}"),
                         x509.NameAttribute(NameOID.COMMON_NAME, f"{fleet} fleet CA")])
    ca_cert = (x509.CertificateBuilder()
               .subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=ca_days))
               .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                            key_encipherment=False, data_encipherment=False, key_agreement=False,
                                            key_cert_sign=True, crl_sign=True, encipher_only=False,
                                            decipher_only=False), critical=True)
               .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
               .sign(ca_key, hashes.SHA256()))
    _write_key(out / "ca.key", ca_key)
    _write_cert(out / "ca.pem", ca_cert)

    def issue(cn: str) -> MemberFiles:
        key = _new_key()
        cert = _member_cert(cn, fleet, key, ca_cert, ca_key, tuple(hosts.get(cn, ())), days, now)
        files = MemberFiles(cn, out / "ca.pem", out / f"{cn}.pem", out / f"{cn}.key")
        _write_key(files.key, key)
        _write_cert(files.cert, cert)
        return files

    members = {n: issue(n) for n in names}
    mon = issue(MONITOR_CN) if monitor else None
    return FleetCerts(fleet, out / "ca.pem", out / "ca.key", members, mon)


def _parse_hosts(items: Sequence[str]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for it in items:
        name, sep, addr = it.partition("=")
        if not sep or not name or not addr:
            raise ValueError(f"--host {it!r}: expected NAME=ADDRESS")
        out.setdefault(name, []).extend(a for a in addr.split(",") if a)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """CLI; exit 0 on success, 2 on a usage error (message names the option and the fix)."""
    ap = argparse.ArgumentParser(prog="python -m companion.ground.certs", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="directory for the CA and the certificates")
    ap.add_argument("--fleet", required=True, help="fleet name")
    ap.add_argument("--vehicles", required=True, help="comma-separated vehicle names, e.g. leader,f1,f2")
    ap.add_argument("--monitor", action="store_true", help="also issue the monitor's read-only certificate")
    ap.add_argument("--days", type=int, default=DEFAULT_DAYS, help=f"member validity (default {DEFAULT_DAYS})")
    ap.add_argument("--ca-days", type=int, default=DEFAULT_CA_DAYS, help=f"CA validity (default {DEFAULT_CA_DAYS})")
    ap.add_argument("--host", action="append", default=[], metavar="NAME=ADDR[,ADDR]",
                    help="extra subject alternative names of a member (its IP or DNS name); repeat")
    ap.add_argument("--force", action="store_true", help="overwrite an existing CA in --out")
    args = ap.parse_args(argv)
    try:
        fc = make_fleet_certs(args.out, args.fleet, [v.strip() for v in args.vehicles.split(",") if v.strip()],
                              monitor=args.monitor, days=args.days, ca_days=args.ca_days,
                              hosts=_parse_hosts(args.host), force=args.force)
    except (ValueError, MessageError, FileExistsError) as exc:
        print(f"certs: {exc}; fix: correct the options (see --help)", file=sys.stderr)
        return 2
    print(f"fleet {fc.fleet}: CA {fc.ca} (keep {fc.ca_key} offline)")
    for m in [*fc.members.values(), *([fc.monitor] if fc.monitor else [])]:
        print(f"  {m.name}: tls_cert = {str(m.cert)!r}, tls_key = {str(m.key)!r}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
