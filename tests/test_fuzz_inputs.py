"""Fuzzing the companion's inputs, bounded in time: its MAVLink endpoint and its Zenoh subscriptions.

What already existed and is not repeated here: the pure telemetry checks under hypothesis
(``test_telemetry_checks.py``), the payload codecs under random/truncated/bit-flipped bytes
(``test_messages.py``), valid-CRC random payloads fed to the link's parser directly and NaN telemetry over UDP
(``test_mavlink_attacks.py``), fixed malformed payloads on a peer's key (``test_bus.py``) and forged
messages through TLS (``test_zenoh_security.py``). Added here, all over real sockets:

- MAVLink: hypothesis-generated datagrams (random bytes, bit flips, truncations, wrong lengths, valid CRCs
  round garbage, NaN/inf/extreme fields) sent over real UDP both from a foreign socket and from the pinned
  autopilot's own address while the link streams closed-loop setpoints; a flood of thousands of datagrams
  from both. Every SET_ATTITUDE_TARGET the link emits is captured by the test's autopilot socket.
- Zenoh: hypothesis-generated malformed payloads (wrong version, kind, name, lengths, oversize, status JSON
  fields of the wrong type, bad enums, NaN encodings) on a member's own keys, through a mutual-TLS session
  holding that member's certificate and through a plain session of an unsecured fleet, interleaved with
  genuine messages: the bus drops exactly what the codec refuses, and only genuine messages reach
  ``peer_state``/``peer_plan``/``peer_status``.

The flight with real processes (fuzzing a companion through the simulator's link and its Zenoh peers) is
in ``test_logs_survive.py``.
"""
from __future__ import annotations

import json
import math
import socket
import struct
import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from pymavlink.dialects.v20 import common as mav

from companion.core.elements import TrajState
from companion.onboard.mavlink_link import MavlinkLink, SetpointStreamer
from companion.onboard.setpoint import SetpointController
from conftest import free_udp_ports
from test_mavlink_attacks import Autopilot, _reframe

FUZZ = settings(max_examples=250, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ----------------------------------------------------------------------------------------------------
# MAVLink: what a datagram can be


def _samples(enc: mav.MAVLink) -> list:
    """One valid message of every telemetry type the link reads (not HEARTBEAT / EXTENDED_SYS_STATE: a
    mode or landed state from the pinned, authenticated autopilot is believed by design)."""
    return [enc.local_position_ned_encode(1, 1.0, 2.0, -3.0, 0, 0, 0),
            enc.attitude_quaternion_encode(1, 1, 0, 0, 0, 0, 0, 0),
            enc.attitude_encode(1, 0, 0, 0, 0, 0, 0),
            enc.system_time_encode(int(time.time() * 1e6), 1),
            enc.home_position_encode(0, 0, 0, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0),
            enc.global_position_int_encode(1, 0, 0, 0, 0, 0, 0, 0, 0),
            enc.param_value_encode(b"MPC_THR_HOVER", 0.5, 9, 1, 0),
            enc.command_ack_encode(400, 0, 0, 0, 200, 191),
            enc.sys_status_encode(0, 0, 0, 500, 12000, -1, 90, 0, 0, 0, 0, 0, 0),
            enc.vfr_hud_encode(0, 0, 0, 50, 2.5, 0)]


_ENC = mav.MAVLink(None, srcSystem=1, srcComponent=1)
_SAMPLES = _samples(_ENC)
_FRAMES = [bytes(m.pack(_ENC)) for m in _SAMPLES]
_SPECIAL = [math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, -0.0, 1e5, 1e4 + 1]
f32 = st.one_of(st.sampled_from(_SPECIAL), st.floats(width=32, allow_nan=True, allow_infinity=True))


@st.composite
def _bad_field_frame(draw) -> bytes:
    """A correctly framed message whose fields are NaN, inf or far out of range."""
    tb = draw(st.integers(0, 2**32 - 1))
    kind = draw(st.sampled_from(["lpn", "attq", "att", "gpi", "home"]))
    if kind == "lpn":
        m = _ENC.local_position_ned_encode(tb, *[draw(f32) for _ in range(6)])
    elif kind == "attq":
        m = _ENC.attitude_quaternion_encode(tb, *[draw(f32) for _ in range(7)])
    elif kind == "att":
        m = _ENC.attitude_encode(tb, *[draw(f32) for _ in range(6)])
    elif kind == "gpi":
        i32 = st.integers(-2**31, 2**31 - 1)
        m = _ENC.global_position_int_encode(tb, draw(i32), draw(i32), draw(i32), draw(i32), 0, 0, 0, 0)
    else:
        i32 = st.integers(-2**31, 2**31 - 1)
        m = _ENC.home_position_encode(draw(i32), draw(i32), draw(i32), draw(f32), draw(f32), draw(f32),
                                      [draw(f32) for _ in range(4)], 0, 0, 0)
    return bytes(m.pack(_ENC))


@st.composite
def _mutated_frame(draw) -> bytes:
    i = draw(st.integers(0, len(_FRAMES) - 1))
    frame = bytearray(_FRAMES[i])
    how = draw(st.sampled_from(["flip", "truncate", "length", "garbage_crc_ok", "concat"]))
    if how == "flip":
        for _ in range(draw(st.integers(1, 4))):
            frame[draw(st.integers(0, len(frame) - 1))] ^= 1 << draw(st.integers(0, 7))
        return bytes(frame)
    if how == "truncate":
        return bytes(frame[:draw(st.integers(0, len(frame) - 1))])
    if how == "length":          # the length byte lies (the CRC is then wrong too)
        frame[1] = draw(st.integers(0, 255))
        return bytes(frame)
    if how == "garbage_crc_ok":  # what a forger can make: any payload, any length, a valid CRC
        m = _SAMPLES[i]
        payload = draw(st.binary(min_size=0, max_size=m.unpacker.size + 8))
        return _reframe(bytes(frame), payload, m.crc_extra)
    # several frames in one datagram, the last one cut
    other = _FRAMES[draw(st.integers(0, len(_FRAMES) - 1))]
    return bytes(frame) + other[:draw(st.integers(1, len(other)))]


DATAGRAM = st.one_of(st.binary(min_size=0, max_size=300), _mutated_frame(), _bad_field_frame())


def _tilt_rad(q) -> float:
    w, x, y, z = q
    # body z axis in NED: its angle from the NED z axis
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))


def _assert_setpoints_sane(msgs, tilt_max_rad: float) -> int:
    sps = [m for m in msgs if m.get_type() == "SET_ATTITUDE_TARGET"]
    for m in sps:
        q = [float(v) for v in m.q]
        assert all(math.isfinite(v) for v in (*q, m.thrust)), m
        assert abs(math.sqrt(sum(v * v for v in q)) - 1.0) < 1e-3, m
        assert 0.0 <= m.thrust <= 1.0, m
        assert _tilt_rad(q) <= tilt_max_rad + math.radians(0.5), (math.degrees(_tilt_rad(q)), m)
    return len(sps)


class _Rig:
    """A link in control of a test autopilot socket, streaming closed-loop setpoints at 50 Hz, and a
    foreign socket on the same host."""

    def __init__(self):
        port = free_udp_ports(1)[0]
        self.link = MavlinkLink(f"udpin:127.0.0.1:{port}", source_system=200, link_loss_s=2.0)
        self.ap = Autopilot(port)
        self.foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.foreign.bind(("127.0.0.1", 0))
        self.dest = ("127.0.0.1", port)
        self.ctrl = SetpointController()
        self.streamer = None

    def take_control(self):
        link = self.link
        link.connect(3.0)
        link.arm(2.0)
        ref = TrajState(0.0, np.array([1.0, 2.0, -3.0]), np.zeros(3), np.zeros(3), 0.0, 0.0)

        def closed_loop(t_s):
            tel = link.telemetry()
            if tel.pos_ned_m is None:
                return self.ctrl.hover_setpoint(0.0)
            return self.ctrl.step(t_s, 0.02, ref, tel.pos_ned_m, tel.vel_ned_mps, tel.quat_wxyz)
        self.streamer = SetpointStreamer(link, 50.0, closed_loop).start()
        time.sleep(0.5)
        link.start_offboard(timeout_s=2.0, min_stream_s=0.3)
        assert link.in_control

    def from_pinned(self, data: bytes) -> None:
        self.ap.sock.sendto(data, self.dest)      # the autopilot's own address: the pinned endpoint

    def from_foreign(self, data: bytes) -> None:
        self.foreign.sendto(data, self.dest)

    def close(self):
        if self.streamer is not None:
            self.streamer.stop()
        self.link.close()
        self.ap.close()
        self.foreign.close()


@pytest.fixture
def rig():
    r = _Rig()
    try:
        r.take_control()
        yield r
    finally:
        r.close()


def _alive(r: _Rig) -> None:
    """The link and its threads still run and it still hears the genuine autopilot."""
    link = r.link
    assert link._rx_thread.is_alive() and link._hb_thread.is_alive()
    assert r.streamer.running and link.in_control and not link.link_lost and not link.offboard_lost_to_other
    assert link.stats["rx_handler_errors"] == 0 and r.streamer.stats().errors == 0
    assert link.wait_for(lambda t: t.pos_age_s < 0.2 and t.heartbeat_age_s < 0.5, 2.0) is not None


@pytest.mark.network
def test_fuzzed_datagrams_from_a_foreign_socket_and_the_pinned_autopilot_never_crash_or_bend_a_setpoint(rig):
    sent = {"pinned": 0, "foreign": 0}

    @FUZZ
    @given(data=DATAGRAM, pinned=st.booleans())
    def one(data, pinned):
        (rig.from_pinned if pinned else rig.from_foreign)(data)
        sent["pinned" if pinned else "foreign"] += 1
    t0 = time.monotonic()
    one()
    time.sleep(0.5)
    print(f"fuzzed {sent} datagrams in {time.monotonic() - t0:.1f} s; drops {rig.link.drop_counts()}")
    _alive(rig)
    drops = rig.link.drop_counts()
    assert drops.get("rx_malformed", 0) > 0 and drops.get("rx_foreign_endpoint", 0) > 0
    assert drops.get("rx_range_nonfinite", 0) > 0 and drops.get("rx_range_dropped", 0) > 0
    tel = rig.link.telemetry()
    lim = rig.link.limits
    assert np.isfinite(tel.pos_ned_m).all() and np.abs(tel.pos_ned_m).max() <= lim.pos_max_m
    assert np.isfinite(tel.vel_ned_mps).all()
    if tel.quat_wxyz is not None:
        assert abs(np.linalg.norm(tel.quat_wxyz) - 1.0) <= lim.quat_norm_tol
    n = _assert_setpoints_sane(list(rig.ap.received), rig.ctrl.limits.tilt_max_rad)
    assert n > 50


@pytest.mark.network
def test_a_flood_of_thousands_of_datagrams_from_both_addresses_leaves_the_stream_running(rig):
    """2 s of datagrams as fast as this process can send them (random bytes and well-formed frames from a
    stranger, truncated and NaN frames from the autopilot's address; the kernel drops what the socket
    buffer cannot hold): nothing crashes, setpoints keep flowing to the autopilot meanwhile, the genuine
    telemetry is still believed afterwards, and what reached the link is counted by reason."""
    rng = np.random.default_rng(7)
    n_sp_before = _assert_setpoints_sane(list(rig.ap.received), rig.ctrl.limits.tilt_max_rad)
    nan_lpn = bytes(_ENC.local_position_ned_encode(5, math.nan, 0, 0, 0, 0, 0).pack(_ENC))
    junk = [bytes(rng.integers(0, 256, int(rng.integers(1, 280)), dtype=np.uint8)) for _ in range(200)]
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < 2.0:
        rig.from_foreign(junk[k % len(junk)])
        rig.from_foreign(_FRAMES[k % len(_FRAMES)])                  # well-formed, wrong sender
        rig.from_pinned(_FRAMES[k % len(_FRAMES)][:-3])              # truncated
        rig.from_pinned(nan_lpn)
        k += 1
    n_sp_flood = _assert_setpoints_sane(list(rig.ap.received), rig.ctrl.limits.tilt_max_rad) - n_sp_before
    time.sleep(0.5)
    _alive(rig)
    _assert_setpoints_sane(list(rig.ap.received), rig.ctrl.limits.tilt_max_rad)
    drops = rig.link.drop_counts()
    print(f"flood of {4 * k} datagrams in 2 s: {n_sp_flood} setpoints meanwhile; drops {drops}")
    assert 4 * k >= 2000
    assert n_sp_flood >= 20          # 50 Hz nominal: the stream went on through the flood
    assert drops.get("rx_foreign_endpoint", 0) >= 100 and drops.get("rx_malformed", 0) >= 100
    assert drops.get("rx_range_nonfinite", 0) >= 100
    assert rig.link.pinned_endpoint == rig.ap.sock.getsockname()


# ----------------------------------------------------------------------------------------------------
# Zenoh
