"""Verify signed MAVLink 2 frames (pure code: the local time is an argument).

A signed MAVLink 2 frame ends with a 13-byte block: link id (1 byte), timestamp (6 bytes, little endian,
units of 10 microseconds since 2015-01-01 00:00:00 UTC) and signature (the first 6 bytes of
SHA-256(secret key + every byte of the frame before the signature)). The incompatibility flag bit 0
says the block is there.

:class:`Verifier` checks, in this order, and changes its replay state only when every check passed:

1. the frame is MAVLink 2 and carries a signature block (else ``UNSIGNED``);
2. the signature is right for the key (else ``BAD_SIGNATURE``);
3. the timestamp is not further ahead of the local clock than ``max_skew_s`` (else ``FUTURE``);
4. the timestamp was never accepted before on the same (sysid, compid, link id) stream and is later
   than the newest accepted one minus ``reorder_window_s`` (else ``REPLAYED``); a stream seen for the
   first time must be no older than ``max_skew_s`` (else ``STALE``).

Senders give every frame of a stream a new, increasing timestamp. The MAVLink signing rule in its strict
form (later than the newest) drops every frame that a network delivers out of order: over a link with
100 +/- 50 ms of delay jitter that was most of the autopilot's heartbeats, and the companion declared
the link lost. A short window behind the newest timestamp (default 0.5 s), with every timestamp accepted
inside it remembered, lets reordered frames through and still refuses every frame seen before; a
frame older than the window is refused as a replay, as in the strict rule (``reorder_window_s = 0``).

pymavlink's own check records the timestamp before it compares the signature, so one forged frame
with a far-future timestamp makes it refuse the genuine sender from then on; here a forged frame is
rejected at step 2 and leaves nothing behind.
"""
from __future__ import annotations

import bisect
import enum
import hashlib
import hmac
from collections import Counter

MAVLINK_EPOCH_UNIX_S = 1_420_070_400          # 2015-01-01 00:00:00 UTC
SIGNATURE_BLOCK_LEN = 13
_STX_V2 = 0xFD
_HEADER_LEN_V2 = 10
_IFLAG_SIGNED = 0x01


def timestamp_from_unix(unix_s: float) -> int:
    """MAVLink signing timestamp (10 us units since 2015-01-01 UTC) of a unix time in seconds."""
    return max(0, int((unix_s - MAVLINK_EPOCH_UNIX_S) * 100_000))


def signature(key: bytes, signed_part: bytes) -> bytes:
    """The 6-byte signature of ``signed_part`` (the frame up to and including the timestamp)."""
    return hashlib.sha256(bytes(key) + bytes(signed_part)).digest()[:6]


class Verdict(enum.Enum):
    OK = "ok"
    UNSIGNED = "unsigned"
    MALFORMED = "malformed"
    BAD_SIGNATURE = "bad_signature"
    FUTURE = "future"
    REPLAYED = "replayed"
    STALE = "stale"
    REORDERED = "reordered"     # authentic and new, but older than the stream's newest (inside the window)


class Verifier:
    """Checks signed frames against one secret key; keeps per-stream timestamps.

    Parameters
    ----------
    key : bytes
        The 32-byte secret key.
    max_skew_s : float
        How far a timestamp may be ahead of the local clock, and how old a new stream's first
        timestamp may be, s (default 60).
    reorder_window_s : float
        How far behind the newest accepted timestamp of a stream a frame not seen before is still
        accepted (a frame the network delivered out of order), s (default 0.5; 0 is the strict rule).
    """

    def __init__(self, key: bytes, max_skew_s: float = 60.0, reorder_window_s: float = 0.5):
        if len(key) != 32:
            raise ValueError("a MAVLink signing key has 32 bytes")
        if not max_skew_s > 0:
            raise ValueError("max_skew_s must be > 0")
        if not 0 <= reorder_window_s <= max_skew_s:
            raise ValueError("reorder_window_s must be >= 0 and <= max_skew_s")
        self._key = bytes(key)
        self.max_skew_s = float(max_skew_s)
        self.reorder_window_s = float(reorder_window_s)
        self._window = int(self.reorder_window_s * 100_000)
        # per stream: the accepted timestamps inside the window, ascending (the newest last)
        self._recent: dict[tuple[int, int, int], list[int]] = {}
        self.counts: Counter = Counter()

    def last_timestamp(self, sysid: int, compid: int, link_id: int) -> int | None:
        """The newest accepted timestamp of a stream (None if never)."""
        recent = self._recent.get((sysid, compid, link_id))
        return recent[-1] if recent else None

    def verify(self, frame: bytes, now_unix_s: float) -> Verdict:
        """Judge one whole frame received at local unix time ``now_unix_s``."""
        v = self._verify(bytes(frame), now_unix_s)
        self.counts[v.value] += 1
        return v

    def _verify(self, f: bytes, now_unix_s: float) -> Verdict:
        if len(f) < _HEADER_LEN_V2 + 2 or f[0] != _STX_V2 or not f[2] & _IFLAG_SIGNED:
            return Verdict.UNSIGNED
        if len(f) != _HEADER_LEN_V2 + f[1] + 2 + SIGNATURE_BLOCK_LEN:
            return Verdict.MALFORMED
        if not hmac.compare_digest(signature(self._key, f[:-6]), f[-6:]):
            return Verdict.BAD_SIGNATURE
        ts = int.from_bytes(f[-12:-6], "little")
        now_ts = timestamp_from_unix(now_unix_s)
        skew = int(self.max_skew_s * 100_000)
        if ts > now_ts + skew:
            return Verdict.FUTURE
        stream = (f[5], f[6], f[-13])
        recent = self._recent.get(stream)
        if recent is None:
            if ts < now_ts - skew:
                return Verdict.STALE
            self._recent[stream] = [ts]
            return Verdict.OK
        newest = recent[-1]
        if ts > newest:
            recent.append(ts)
            # forget what fell out of the window (frames that old are refused by the rule below)
            del recent[:bisect.bisect_right(recent, ts - self._window)]
            if not recent:
                recent.append(ts)
            return Verdict.OK
        i = bisect.bisect_left(recent, ts)
        if ts <= newest - self._window or (i < len(recent) and recent[i] == ts):
            return Verdict.REPLAYED
        recent.insert(i, ts)
        return Verdict.REORDERED
