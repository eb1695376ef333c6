"""Signing outgoing frames with pymavlink's encoder, and SETUP_SIGNING (message 256).

pymavlink signs every frame a ``MAVLink`` object packs once ``mav.signing.sign_outgoing`` is set, and
adds 1 to ``mav.signing.timestamp`` per frame. It never ties that timestamp to a clock, so
:func:`stamp` must be called before sending (cheap; at least once per send burst) to keep it at the
wall clock, never backwards.
"""
from __future__ import annotations

from mavsign.verify import timestamp_from_unix

_ZERO_KEY = bytes(32)


def enable_signing(mav, key: bytes, link_id: int, now_unix_s: float) -> None:
    """Make the pymavlink encoder ``mav`` sign everything it sends with ``key`` on ``link_id`` (0..255)."""
    if len(key) != 32:
        raise ValueError("a MAVLink signing key has 32 bytes")
    if not 0 <= link_id <= 255:
        raise ValueError("link_id must be 0..255")
    mav.signing.secret_key = bytes(key)
    mav.signing.link_id = int(link_id)
    mav.signing.sign_outgoing = True
    stamp(mav, now_unix_s)


def stamp(mav, now_unix_s: float) -> None:
    """Advance the encoder's signing timestamp to the wall clock (it only ever moves forward)."""
    mav.signing.timestamp = max(int(mav.signing.timestamp), timestamp_from_unix(now_unix_s))


def setup_signing_fields(key: bytes, now_unix_s: float) -> tuple[list[int], int]:
    """``(secret_key, initial_timestamp)`` fields of a SETUP_SIGNING message for ``key``."""
    if len(key) != 32:
        raise ValueError("a MAVLink signing key has 32 bytes")
    return list(bytes(key)), timestamp_from_unix(now_unix_s)


def parse_setup_signing(msg) -> tuple[bytes | None, int]:
    """Key and initial timestamp of a decoded SETUP_SIGNING; key None means "disable signing" (all zero)."""
    key = bytes(bytearray(msg.secret_key))
    return (None if key == _ZERO_KEY else key), int(msg.initial_timestamp)
