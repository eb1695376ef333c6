"""MAVLink 2 signing (mavsign/): key files, verify-before-timestamp, replay and skew rules."""
import os
import random
import stat
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from mavsign import (KeyFileError, Verdict, Verifier, enable_signing, parse_setup_signing, read_key,
                     setup_signing_fields, stamp, timestamp_from_unix, write_key)

KEY = bytes(range(32))


class _Sink:
    def __init__(self):
        self.frames = []

    def write(self, b):
        self.frames.append(bytes(b))


def encoder(key=KEY, sysid=1, compid=1, link_id=0, now=None):
    sink = _Sink()
    m = mav.MAVLink(sink, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        enable_signing(m, key, link_id, time.time() if now is None else now)
    return m, sink


def heartbeat(m, sink, custom_mode=0):
    m.send(m.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 1, custom_mode, 3))
    return sink.frames[-1]


def test_key_files_hex_and_binary_and_their_errors(tmp_path):
    k = write_key(tmp_path / "a.key")
    assert read_key(tmp_path / "a.key") == k
    assert stat.S_IMODE((tmp_path / "a.key").stat().st_mode) == 0o600
    assert (tmp_path / "a.key").read_text().strip() == k.hex()
    kb = write_key(tmp_path / "b.key", fmt="binary")
    assert read_key(tmp_path / "b.key") == kb and (tmp_path / "b.key").stat().st_size == 32
    with pytest.raises(FileExistsError):
        write_key(tmp_path / "a.key")
    with pytest.raises(KeyFileError, match="does not exist.*python -m mavsign create"):
        read_key(tmp_path / "missing.key")
    os.chmod(tmp_path / "a.key", 0o644)
    with pytest.raises(KeyFileError, match="chmod 600"):
        read_key(tmp_path / "a.key")
    short = tmp_path / "short.key"
    short.write_bytes(b"abc")
    os.chmod(short, 0o600)
    with pytest.raises(KeyFileError, match="not a 32-byte key"):
        read_key(short)


def test_cli_creates_a_key_directory(tmp_path):
    env = dict(os.environ)
    r = subprocess.run([sys.executable, "-m", "mavsign", "create-dir", str(tmp_path / "keys"), "--sysids", "1", "2"],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert read_key(tmp_path / "keys" / "1.key") != read_key(tmp_path / "keys" / "2.key")
    r = subprocess.run([sys.executable, "-m", "mavsign", "create", str(tmp_path / "keys" / "1.key")],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "--force" in r.stderr and "Traceback" not in r.stderr


def test_genuine_frames_pass_unsigned_and_wrong_key_fail():
    now = time.time()
    v = Verifier(KEY)
    m, sink = encoder(now=now)
    assert v.verify(heartbeat(m, sink), now) is Verdict.OK
    assert v.verify(heartbeat(m, sink), now) is Verdict.OK
    plain, psink = encoder(key=None)
    assert v.verify(heartbeat(plain, psink), now) is Verdict.UNSIGNED
    evil, esink = encoder(key=bytes(32 * [7]), now=now + 1)
    assert v.verify(heartbeat(evil, esink), now) is Verdict.BAD_SIGNATURE
    # one bit flipped anywhere in the signed part
    f = bytearray(heartbeat(m, sink))
    f[12] ^= 1
    assert v.verify(bytes(f), now) is Verdict.BAD_SIGNATURE
    assert v.counts["ok"] == 2 and v.counts["bad_signature"] == 2


def test_replay_and_skew_rules():
    now = time.time()
    v = Verifier(KEY, max_skew_s=10.0)
    m, sink = encoder(now=now)
    f1 = heartbeat(m, sink)
    f2 = heartbeat(m, sink)
    assert v.verify(f2, now) is Verdict.OK
    assert v.verify(f2, now) is Verdict.REPLAYED          # the same frame again
    assert v.verify(f1, now) is Verdict.REORDERED         # an older one, never seen: reordered, inside the window
    assert v.verify(f1, now) is Verdict.REPLAYED          # ... but only once
    fut, fsink = encoder(now=now + 60)                    # the genuine key, but 60 s ahead
    assert v.verify(heartbeat(fut, fsink), now) is Verdict.FUTURE
    old, osink = encoder(sysid=9, now=now - 60)           # a new stream starting 60 s in the past
    assert v.verify(heartbeat(old, osink), now) is Verdict.STALE
    # streams are per (sysid, compid, link_id): another link id has its own timestamps
    other, osink2 = encoder(link_id=3, now=now - 5)
    assert v.verify(heartbeat(other, osink2), now) is Verdict.OK
    assert v.last_timestamp(1, 1, 3) is not None and v.last_timestamp(1, 1, 0) is not None


def test_reordered_frames_pass_inside_the_window_and_replays_never_do():
    now = time.time()
    m, sink = encoder(now=now)
    frames = []
    for i in range(40):                                   # 40 frames, 20 ms apart on the sender's clock
        stamp(m, now + 0.02 * i)
        frames.append(heartbeat(m, sink))
    # a network with 100 +/- 50 ms of jitter delivers them out of order
    rng = random.Random(1)
    arrival_s = [0.02 * i + rng.uniform(0.05, 0.15) for i in range(40)]
    order = sorted(range(40), key=arrival_s.__getitem__)
    assert order != sorted(order)
    strict, windowed = Verifier(KEY, reorder_window_s=0.0), Verifier(KEY)
    got_strict = [strict.verify(frames[i], now + 1) for i in order]
    got = [windowed.verify(frames[i], now + 1) for i in order]
    assert all(g in (Verdict.OK, Verdict.REORDERED) for g in got)
    assert any(g is Verdict.REORDERED for g in got)
    assert sum(g is Verdict.REPLAYED for g in got_strict) > 5   # the strict rule loses many of them
    # every one of them replayed, in any order, is refused
    assert all(windowed.verify(frames[i], now + 1) is Verdict.REPLAYED for i in reversed(order))
    # a frame older than the window is refused even if never seen
    old = frames[0]
    w2 = Verifier(KEY, reorder_window_s=0.1)
    assert w2.verify(frames[-1], now + 1) is Verdict.OK          # 0.78 s newer than frames[0]
    assert w2.verify(old, now + 1) is Verdict.REPLAYED
    with pytest.raises(ValueError):
        Verifier(KEY, max_skew_s=1.0, reorder_window_s=2.0)


def _forged_far_future(genuine_frame: bytes, years: float = 10.0) -> bytes:
    """The genuine frame with its timestamp pushed far ahead; the attacker cannot recompute the signature."""
    f = bytearray(genuine_frame)
    ts = int.from_bytes(f[-12:-6], "little") + int(years * 365 * 86400 * 100_000)
    f[-12:-6] = ts.to_bytes(6, "little")
    return bytes(f)


def test_a_forged_far_future_frame_locks_out_pymavlink_but_not_our_verifier():
    now = time.time()
    m, sink = encoder(now=now)
    first = heartbeat(m, sink)
    forged = _forged_far_future(heartbeat(m, sink))
    later = [heartbeat(m, sink) for _ in range(5)]

    # pymavlink's receiver with the right key
    rx = mav.MAVLink(None)
    rx.signing.secret_key = KEY
    rx.robust_parsing = True
    assert [x.get_type() for x in rx.parse_buffer(first)] == ["HEARTBEAT"]
    rx.parse_buffer(forged)                            # rejected (bad signature) ...
    got = [x.get_type() for f in later for x in (rx.parse_buffer(f) or [])]
    assert "HEARTBEAT" not in got, "pymavlink's flaw seems fixed: it recorded the forged timestamp before"
    assert rx.signing.badsig_count >= 1 + len(later)   # ... but the genuine sender is now locked out

    ours = Verifier(KEY)
    assert ours.verify(first, now) is Verdict.OK
    assert ours.verify(forged, now) is Verdict.BAD_SIGNATURE
    assert [ours.verify(f, now) for f in later] == [Verdict.OK] * len(later)


def test_outgoing_timestamp_follows_the_wall_clock_and_never_goes_back():
    now = time.time()
    m, sink = encoder(now=now)
    t0 = m.signing.timestamp
    assert abs(t0 - timestamp_from_unix(now)) <= 1
    heartbeat(m, sink)
    stamp(m, now - 100)                                 # a clock step back must not rewind it
    assert m.signing.timestamp == t0 + 1
    stamp(m, now + 1)
    assert m.signing.timestamp == timestamp_from_unix(now + 1)


def test_setup_signing_round_trip():
    key, ts = setup_signing_fields(KEY, 1_700_000_000.0)
    m, sink = encoder(key=None)
    m.send(m.setup_signing_encode(1, 1, key, ts))
    rx = mav.MAVLink(None)
    msg = rx.parse_buffer(sink.frames[-1])[0]
    assert parse_setup_signing(msg) == (KEY, ts)
    m.send(m.setup_signing_encode(1, 1, [0] * 32, 0))
    assert parse_setup_signing(rx.parse_buffer(sink.frames[-1])[0])[0] is None
