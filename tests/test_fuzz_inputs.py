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
import time

import numpy as np
import zenoh
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from pymavlink.dialects.v20 import common as mav

from companion.core.elements import Element, Trajectory, TrajState
from companion.onboard import messages as M
from companion.onboard.bus import Kind, ZenohBus, key, zenoh_config
from companion.onboard.config import ZenohConfig
from companion.onboard.mavlink_link import MavlinkLink, SetpointStreamer
from companion.onboard.messages import FlightMode, MessageError, Phase, PlanMsg, StateMsg, StatusMsg
from companion.onboard.setpoint import SetpointController
from companion.scenario import Role
from conftest import free_tcp_port, free_udp_ports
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
    assert link.stats["tx_setpoints_refused"] == 0      # the controller never even produced a bad one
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

FLEET = "tfuzz"
BLOCK = zenoh.CongestionControl.BLOCK
MEMBERS = ["leader", "f1", "f2"]
_KIND_OF = {Kind.STATE: StateMsg, Kind.PLAN: PlanMsg, Kind.STATUS: StatusMsg}


def _g_state(t: float) -> StateMsg:
    return StateMsg("leader", t, (1.0, 2.0, -2.5), (0.5, 0.0, 0.0), 0.1, Role.LEADER, FlightMode.OFFBOARD, True,
                    Phase.FORMATION)


def _g_plan(t: float, seq: int) -> PlanMsg:
    return PlanMsg.from_trajectory("leader", t, seq, Trajectory(t, (0.0, 0.0, -2.5), 0.0,
                                                                (Element(1.0, 0.0, 0.1, 1.0),) * 5))


def _g_status(t: float) -> StatusMsg:
    return StatusMsg("leader", t, Phase.FORMATION, solve_ms=20.0, link_age_s=0.01, setpoint_rate_hz=60.0)


_STATUS_OK = json.loads(_g_status(1.7e9).encode()[M._ENVELOPE.size + len("leader"):])
_WRONG = st.one_of(st.text(max_size=20), st.lists(st.integers(), max_size=3), st.dictionaries(st.text(max_size=3),
                   st.integers(), max_size=2), st.booleans(), st.none(), st.integers(-10**30, 10**30),
                   st.floats(allow_nan=False, allow_infinity=False))
_NONFINITE_JSON = ["NaN", "Infinity", "-Infinity", "1e400", "-1e999"]


def _env(kind: int, name: bytes = b"leader", version: int = M.VERSION, pub_seq: int = 0) -> bytes:
    return M._ENVELOPE.pack(M.MAGIC, version, kind, pub_seq, len(name)) + name


@st.composite
def _bad_status(draw) -> bytes:
    doc = dict(_STATUS_OK)
    how = draw(st.sampled_from(["wrong_type", "bad_enum", "nonfinite", "unknown_field", "missing", "oversize",
                                "not_object", "bad_drops"]))
    f = draw(st.sampled_from(sorted(doc)))
    if how == "wrong_type":
        doc[f] = draw(_WRONG)
    elif how == "bad_enum":
        doc[draw(st.sampled_from(["phase", "failsafe", "solve_status", "loss_action"]))] = draw(
            st.one_of(st.text(max_size=12), st.integers(), st.sampled_from(["FORMATION", "Hold", "none ", ""])))
    elif how == "unknown_field":
        doc[draw(st.text(min_size=1, max_size=10).filter(lambda k: k not in doc))] = 1
    elif how == "missing":
        doc.pop(draw(st.sampled_from(["t_s", "phase"])))
    elif how == "oversize":
        doc["detail"] = "x" * draw(st.integers(201, 6000))
    elif how == "bad_drops":
        doc["drops"] = draw(st.one_of(st.just([1, 2]), st.just({"Bad-Key": 1}), st.just({"x": -1}),
                                      st.just({"x": 1.5}), st.just({f"r{i}": 1 for i in range(40)})))
    body = json.dumps(doc, allow_nan=True)
    if how == "nonfinite":
        num = draw(st.sampled_from(["t_s", "solve_ms", "link_age_s", "setpoint_rate_hz"]))
        body = body.replace(f'"{num}": {json.dumps(doc[num])}', f'"{num}": {draw(st.sampled_from(_NONFINITE_JSON))}')
    if how == "not_object":
        body = draw(st.sampled_from(["[1, 2]", '"status"', "null", "{", "{" * 5000, ""]))
    return _env(M.MsgKind.STATUS) + body.encode()


@st.composite
def _bad_state(draw) -> bytes:
    vals = [1.7e9, 1.0, 2.0, -2.5, 0.5, 0.0, 0.0, 0.1]
    codes = [0, 5, 1, 4]
    how = draw(st.sampled_from(["nonfinite", "implausible", "enum", "length"]))
    if how == "nonfinite":
        vals[draw(st.integers(0, 7))] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    elif how == "implausible":
        i = draw(st.integers(0, 6))
        vals[i] = draw(st.sampled_from([1e300, -1e300, 1e12, 2e5])) if i else draw(st.sampled_from([1e300, -1e12]))
    elif how == "enum":
        codes[draw(st.integers(0, 3))] = draw(st.integers(9, 255))
    body = M._STATE_BODY.pack(*vals, *codes)
    if how == "length":
        body = body[:draw(st.integers(0, len(body) - 1))] if draw(st.booleans()) else body + b"\x00"
    return _env(M.MsgKind.STATE) + body


@st.composite
def _bad_plan(draw) -> bytes:
    raw = bytearray(_g_plan(1.7e9, 1).trajectory_bytes)
    how = draw(st.sampled_from(["nonfinite", "implausible", "count", "traj_version", "length", "oversize"]))
    hdr, body, elem = 8, 80, 32
    n_len = None
    if how == "nonfinite":
        off = draw(st.integers(0, (len(raw) - hdr) // 8 - 1)) * 8 + hdr
        struct.pack_into("<d", raw, off, draw(st.sampled_from([math.nan, math.inf, -math.inf])))
    elif how == "implausible":   # speed, yaw rate or duration of one element, or the start position
        off = hdr + body + draw(st.integers(0, 4)) * elem + draw(st.integers(0, 3)) * 8
        if draw(st.booleans()):
            off = hdr + 8 * draw(st.integers(1, 3))
        struct.pack_into("<d", raw, off, draw(st.sampled_from([1e300, -1e300, 1e7, -500.0])))
    elif how == "count":
        struct.pack_into("<I", raw, 4, draw(st.integers(0, 2**32 - 1).filter(lambda n: n != 5)))
    elif how == "traj_version":
        raw[3] = draw(st.integers(0, 255).filter(lambda v: v != raw[3]))
    elif how == "length":
        n_len = draw(st.integers(0, 2**32 - 1).filter(lambda n: n != len(raw)))
    else:                        # more elements than any plan may have
        n = M.PLAN_MAX_ELEMENTS + draw(st.integers(1, 3))
        raw = raw[:hdr + body] + struct.pack("<4d", 1.0, 0.0, 0.0, 1.0) * n
        struct.pack_into("<I", raw, 4, n)
    return _env(M.MsgKind.PLAN) + M._PLAN_BODY.pack(1.7e9, 1, len(raw) if n_len is None else n_len) + bytes(raw)


@st.composite
def _bad_envelope(draw) -> bytes:
    good = draw(st.sampled_from([_g_state(1.7e9).encode(), _g_plan(1.7e9, 1).encode(), _g_status(1.7e9).encode()]))
    b = bytearray(good)
    how = draw(st.sampled_from(["version", "kind", "magic", "name_len", "name_chars", "truncate", "trailing"]))
    if how == "version":
        b[2] = draw(st.integers(0, 255).filter(lambda v: v != M.VERSION))
    elif how == "kind":
        b[3] = draw(st.integers(4, 255) | st.just(0))
    elif how == "magic":
        b[0:2] = draw(st.binary(min_size=2, max_size=2).filter(lambda m: m != M.MAGIC))
    elif how == "name_len":
        b[8] = draw(st.integers(0, 255).filter(lambda n: n != len("leader")))
    elif how == "name_chars":
        b[9 + draw(st.integers(0, 5))] = draw(st.sampled_from(list(b"/*# \x00\xff")))
    elif how == "truncate":
        b = b[:draw(st.integers(0, len(b) - 1))]
    else:
        b += draw(st.binary(min_size=1, max_size=8))
    return bytes(b)


_HUGE = st.tuples(st.integers(60_000, 70_000), st.binary(min_size=1, max_size=16)).map(
    lambda nb: (nb[1] * (nb[0] // len(nb[1]) + 1))[:nb[0]])   # oversize, cheap to generate
ZPAYLOAD = st.one_of(st.binary(max_size=400), _HUGE, _bad_envelope(),
                     _bad_state(), _bad_plan(), _bad_status())


def _expected_verdict(kind: Kind, payload: bytes) -> str:
    """What the bus must do with a fuzz payload on the leader's ``kind`` key (published after genuine ones
    with pub_seq 0): the codec refuses it (malformed), it is of another kind (malformed), or it is a valid
    message that cannot be newer than the genuine stream (replayed)."""
    try:
        msg = M.decode(payload)
    except MessageError:
        return "malformed"
    if not isinstance(msg, _KIND_OF[kind]):
        return "malformed"
    return "foreign" if msg.vehicle != "leader" else "replayed"


class _RecordingBus(ZenohBus):
    """A bus that remembers every message it stored in its peer tables (to prove none was malformed)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.stored: list = []

    def _on_sample(self, kind, sample):
        before = self.stats.accepted
        super()._on_sample(kind, sample)
        if self.stats.accepted > before:
            r = self.last_received(self._peer_of(str(sample.key_expr)) or "", kind)
            if r is not None:
                self.stored.append(r.msg)


def _plain_cfgs(port: int):
    ep = f"tcp/127.0.0.1:{port}"
    return (ZenohConfig(listen=(ep,), lease_ms=500),
            ZenohConfig(listen=("tcp/127.0.0.1:0",), connect=(ep,), lease_ms=500))


def _tls_cfgs(port: int, fc):
    import dataclasses

    victim, attacker = _plain_cfgs(port)
    ep = f"tls/127.0.0.1:{port}"
    f2, ld = fc.members["f2"], fc.members["leader"]
    victim = dataclasses.replace(victim, listen=(ep,), tls_ca=fc.ca, tls_cert=f2.cert, tls_key=f2.key,
                                 access_control=True)
    attacker = dataclasses.replace(attacker, listen=("tls/127.0.0.1:0",), connect=(ep,), tls_ca=fc.ca,
                                   tls_cert=ld.cert, tls_key=ld.key)
    return victim, attacker


@pytest.fixture(scope="module")
def fleet_certs(tmp_path_factory):
    from companion.ground.certs import make_fleet_certs

    return make_fleet_certs(tmp_path_factory.mktemp("fuzzcerts"), FLEET, MEMBERS, monitor=False)


@pytest.mark.network
@pytest.mark.parametrize("secure", [True, False], ids=["mtls-member-cert", "plain-unsecured"])
def test_fuzzed_payloads_on_a_members_own_keys_never_reach_the_peer_tables(secure, fleet_certs):
    """The leader's own keys, written by a session holding the leader's certificate (secure fleet: mutual
    TLS and access control let it through, as they would a compromised or buggy leader) or by anyone (an
    unsecured fleet): f2's bus drops exactly what the codec refuses, by reason, never raises, and its
    peer tables only ever hold the genuine messages published in between."""
    port = free_tcp_port()
    vcfg, acfg = _tls_cfgs(port, fleet_certs) if secure else _plain_cfgs(port)
    genuine: list = []
    expected = {"malformed": 0, "replayed": 0, "foreign": 0}
    sent = [0]
    with _RecordingBus(FLEET, "f2", vcfg, members=MEMBERS, vehicle_time=time.time) as bus, \
            zenoh.open(zenoh_config(acfg)) as raw:
        token = raw.liveliness().declare_token(key(FLEET, "leader", "alive"))
        seq = [0]

        def put_genuine():
            seq[0] += 1
            t = time.time()
            for kind, msg in ((Kind.STATE, _g_state(t)), (Kind.PLAN, _g_plan(t, seq[0])),
                              (Kind.STATUS, _g_status(t))):
                raw.put(key(FLEET, "leader", kind), msg.encode(pub_seq=seq[0]), congestion_control=BLOCK)
                genuine.append(msg)
                sent[0] += 1
        assert bus.wait_for(lambda b: "leader" in b.alive_peers(), 10.0)
        ok = bus.wait_for(lambda b: (put_genuine(), all(b.last_received("leader", k) for k in Kind))[1], 10.0)
        assert ok, bus.stats
        time.sleep(0.3)
        base, sent0 = bus.stats, sent[0]

        @FUZZ
        @given(payload=ZPAYLOAD, kind=st.sampled_from(list(Kind)), k=st.integers(0, 9))
        def one(payload, kind, k):
            raw.put(key(FLEET, "leader", kind), payload, congestion_control=BLOCK)   # lose none on the way
            expected[_expected_verdict(kind, payload)] += 1
            sent[0] += 1
            if k == 0:
                put_genuine()
        one()
        n_fuzz = sum(expected.values())
        assert bus.wait_for(lambda b: b.stats.received - base.received >= sent[0] - sent0, 20.0), \
            (bus.stats, sent[0] - sent0)
        put_genuine()
        assert bus.wait_for(lambda b: b.last_received("leader", Kind.STATE).msg == genuine[-3], 10.0)
        time.sleep(0.2)
        s = bus.stats
        print(f"{'mtls' if secure else 'plain'}: {n_fuzz} fuzz payloads, expected {expected}, bus {s}")
        assert s.callback_errors == 0
        assert s.dropped_malformed - base.dropped_malformed == expected["malformed"]
        assert s.dropped_replayed - base.dropped_replayed == expected["replayed"]
        assert s.dropped_foreign - base.dropped_foreign == expected["foreign"]
        assert expected["malformed"] > 0.9 * n_fuzz
        for m in bus.stored:                      # only genuine messages ever reached the tables
            assert any(m == g and type(m) is type(g) for g in genuine), m
        now = time.monotonic()
        assert bus.peer_state("leader", now, 5.0) == genuine[-3]
        assert bus.peer_plan("leader", now, 5.0) == genuine[-2]
        assert bus.peer_status("leader", now, 5.0) == genuine[-1]
        drops = bus.drop_counts()                 # what the vehicle's status message carries
        assert drops["zenoh_malformed"] == s.dropped_malformed and drops["zenoh_replayed"] == s.dropped_replayed
        del token


@FUZZ
@given(field=st.sampled_from(["v_tau", "v_nu", "omega", "duration", "pos", "t0"]),
       x=st.floats(allow_nan=False, allow_infinity=False).filter(lambda v: abs(v) > 1e6))
def test_finite_but_impossible_plans_are_malformed_like_nan(field, x):
    """Found by the fuzzing: a plan element of 1e300 m/s or a start 1e300 m away passed the codec (it is
    finite) and reached peer_plan. The codec now bounds speeds, yaw rates, durations, positions, times."""
    el = dict(v_tau=1.0, v_nu=0.0, omega=0.1, duration=1.0)
    pos, t0 = (0.0, 0.0, -2.5), 1.7e9
    if field in el:
        el[field] = abs(x) if field == "duration" else x
    elif field == "pos":
        pos = (x, 0.0, -2.5)
    else:
        t0 = math.copysign(max(abs(x), 2 * M.TIME_MAX_S), x)
    try:
        tr = Trajectory(t0, pos, 0.0, (Element(el["v_tau"], el["v_nu"], el["omega"], el["duration"]),))
    except ValueError:
        return     # the trajectory itself refuses it
    with pytest.raises(MessageError, match="plausible"):
        PlanMsg.from_trajectory("leader", 1.7e9, 1, tr)
    with pytest.raises(MessageError, match="plausible"):
        StateMsg("leader", 1.7e9, pos if field == "pos" else (0.0, 0.0, x), (0.0, 0.0, 0.0), 0.0, Role.LEADER,
                 FlightMode.OFFBOARD, True, Phase.FORMATION)
