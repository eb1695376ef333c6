"""Attacks on the companion's MAVLink link over real loopback UDP: a spoofer on another endpoint, forged
or unsigned frames, NaN telemetry and forged time fields change nothing (issue 11, MAVLink part)."""
import math
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from companion.core.elements import TrajState
from companion.onboard.mavlink_link import ConnectTimeout, FlightMode, MavlinkLink, SetpointStreamer, SigningSettings
from companion.onboard.setpoint import SetpointController
from conftest import free_udp_ports
from mavsign import Verdict, Verifier, enable_signing, stamp
from test_mavlink_link import FakeAutopilot

KEY = bytes(range(1, 33))
OFFBOARD = 6 << 16
LOITER = (3 << 24) | (4 << 16)


class Autopilot(FakeAutopilot):
    """The fake autopilot, also streaming position and time, and entering OFFBOARD when asked."""

    def __init__(self, link_port, key=None):
        self.t0 = time.monotonic()
        self.tb_offset_s = 300.0   # booted 5 min ago
        super().__init__(link_port)
        if key is not None:
            enable_signing(self.tx, key, 0, time.time())
        self.on_command = self._command
        self._tel_stop = threading.Event()
        self._tel = threading.Thread(target=self._telemetry, daemon=True)
        self._tel.start()

    def tb_ms(self):
        return int((time.monotonic() - self.t0 + self.tb_offset_s) * 1000)

    def _command(self, m):
        if m.command == mav.MAV_CMD_DO_SET_MODE:
            self.custom_mode = int(m.param2) << 16 | int(m.param3) << 24
        if m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            self.base_mode = (self.base_mode | mav.MAV_MODE_FLAG_SAFETY_ARMED if m.param1 == 1
                              else self.base_mode & ~mav.MAV_MODE_FLAG_SAFETY_ARMED)
        self.ack(m.command, mav.MAV_RESULT_ACCEPTED, m)

    def _telemetry(self):
        k = 0
        while not self._tel_stop.is_set():
            self.tx.send(self.tx.local_position_ned_encode(self.tb_ms(), 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))
            if k % 20 == 0:
                self.tx.send(self.tx.system_time_encode(int(time.time() * 1e6), self.tb_ms()))
            k += 1
            time.sleep(0.02)

    def close(self):
        self._tel_stop.set()
        self._tel.join(1)
        super().close()


class Spoofer:
    """A raw socket on another port that claims to be the vehicle (sysid 1, compid 1)."""

    def __init__(self, link_port, key=None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.dest = ("127.0.0.1", link_port)
        self.tx = mav.MAVLink(self, srcSystem=1, srcComponent=1)
        if key is not None:
            enable_signing(self.tx, key, 0, time.time())
        self.rx = mav.MAVLink(None)
        self.rx.robust_parsing = True

    def write(self, buf):
        self.sock.sendto(buf, self.dest)

    def heartbeat(self, custom_mode=LOITER, base_mode=mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
        self.tx.send(self.tx.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base_mode,
                                              custom_mode, mav.MAV_STATE_ACTIVE))

    def received(self, seconds):
        got = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            got += self.rx.parse_buffer(data) or []
        return got

    def close(self):
        self.sock.close()


def _hover(link):
    ctrl = SetpointController()
    return SetpointStreamer(link, 50.0, lambda t: ctrl.hover_setpoint(0.0)).start()


def _take_control(link, ap):
    link.connect(3.0)
    link.arm(2.0)
    streamer = _hover(link)
    time.sleep(0.5)
    link.start_offboard(timeout_s=2.0, min_stream_s=0.3)
    assert link.in_control
    return streamer


@pytest.fixture
def rig():
    made = []

    def make(key=None, require=True, spoofer_key=None, reorder_window_s=0.0):
        port = free_udp_ports(1)[0]
        signing = (SigningSettings(KEY, require=require, reorder_window_s=reorder_window_s)
                   if key is not None else None)
        link = MavlinkLink(f"udpin:127.0.0.1:{port}", source_system=200, link_loss_s=1.5, signing=signing)
        ap = Autopilot(port, key)
        sp = Spoofer(port, spoofer_key)
        made.extend([link, ap, sp])
        return link, ap, sp
    try:
        yield make
    finally:
        for x in made:
            x.close()


@pytest.mark.network
def test_setpoints_never_follow_a_spoofer_and_its_heartbeat_takes_no_control(rig):
    link, ap, sp = rig()
    streamer = _take_control(link, ap)
    try:
        pinned = link.pinned_endpoint
        assert pinned == ap.sock.getsockname()
        n_ap = len([m for m in ap.received if m.get_type() == "SET_ATTITUDE_TARGET"])
        got = []
        for _ in range(15):                     # 3 s of a spoofer claiming the vehicle's sysid
            sp.heartbeat(LOITER)
            sp.tx.send(sp.tx.local_position_ned_encode(ap.tb_ms(), 50.0, 50.0, -1.0, 0, 0, 0))
            got += sp.received(0.2)
        assert [m for m in got if m.get_type() == "SET_ATTITUDE_TARGET"] == []
        assert len([m for m in ap.received if m.get_type() == "SET_ATTITUDE_TARGET"]) > n_ap + 100
        assert link.pinned_endpoint == pinned
        assert link.in_control and not link.offboard_lost_to_other and streamer.running
        tel = link.telemetry()
        assert tel.mode is FlightMode.OFFBOARD and tel.pos_ned_m[0] == pytest.approx(1.0)
        assert link.stats["rx_foreign_endpoint"] >= 30
        # a forged COMMAND_ACK from the spoofer is not believed either: the genuine autopilot's counts
        sp.tx.send(sp.tx.command_ack_encode(mav.MAV_CMD_DO_SET_MODE, mav.MAV_RESULT_DENIED, 0, 0, 200, 191))
    finally:
        streamer.stop()


@pytest.mark.network
def test_nan_and_impossible_telemetry_is_dropped_and_counted(rig):
    link, ap, sp = rig()
    link.connect(3.0)
    time.sleep(0.3)
    # a streamer closing the loop on the measured state, as the service does
    ctrl = SetpointController()

    def closed_loop(t_s):
        tel = link.telemetry()
        if tel.pos_ned_m is None:
            return None
        ref = TrajState(t_s, np.array([1.0, 2.0, -3.0]), np.zeros(3), np.zeros(3), 0.0, 0.0)
        return ctrl.step(t_s, 0.02, ref, tel.pos_ned_m, tel.vel_ned_mps, tel.quat_wxyz)
    streamer = SetpointStreamer(link, 50.0, closed_loop).start()
    bad = [(math.nan, 0, 0, 0, 0, 0), (0, 0, 0, math.inf, 0, 0), (0, 50_000.0, 0, 0, 0, 0), (0, 0, 0, 300.0, 0, 0)]
    for x in bad:
        ap.tx.send(ap.tx.local_position_ned_encode(ap.tb_ms(), *x))
    ap.tx.send(ap.tx.attitude_quaternion_encode(ap.tb_ms(), math.nan, 0, 0, 0, 0, 0, 0))
    ap.tx.send(ap.tx.attitude_quaternion_encode(ap.tb_ms(), 0.0, 0, 0, 0, 0, 0, 0))
    time.sleep(0.3)
    tel = link.telemetry()
    assert [float(v) for v in tel.pos_ned_m] == [1.0, 2.0, -3.0]
    assert all(math.isfinite(v) for v in tel.vel_ned_mps)
    assert tel.quat_wxyz is None
    s = link.stats
    assert s["rx_range_nonfinite"] >= 3 and s["rx_range_position"] >= 1 and s["rx_range_speed"] >= 1
    assert s["rx_range_quaternion"] >= 1 and s["rx_handler_errors"] == 0
    assert link._rx_thread.is_alive() and link.telemetry().pos_age_s < 0.2   # still receiving
    streamer.stop()
    sps = [m for m in ap.received if m.get_type() == "SET_ATTITUDE_TARGET"]
    assert len(sps) > 5 and streamer.stats().errors == 0
    assert all(math.isfinite(v) for m in sps for v in (*m.q, m.thrust)) and all(0 <= m.thrust <= 1 for m in sps)


@pytest.mark.network
def test_forged_time_boot_does_not_skew_the_vehicle_clock(rig):
    link, ap, sp = rig()
    link.connect(3.0)
    assert link.wait_for(lambda t: link.vehicle_time_unix_s() is not None, 3.0) is not None
    time.sleep(1.0)
    before = link.vehicle_time_unix_s() - time.time()
    for jump_s in (62.0, -40.0):                 # one frame far ahead, one far behind (not near zero)
        ap.tx.send(ap.tx.local_position_ned_encode(max(0, ap.tb_ms() + int(jump_s * 1000)), 9, 9, -9, 0, 0, 0))
        ap.tx.send(ap.tx.system_time_encode(int((time.time() + jump_s) * 1e6), ap.tb_ms()))
    time.sleep(0.5)
    after = link.vehicle_time_unix_s() - time.time()
    assert abs(after - before) < 0.1
    assert link.telemetry().pos_ned_m[0] == pytest.approx(1.0)
    assert link.stats["rx_range_time_jump_forward"] >= 1 and link.stats["rx_range_time_backwards"] >= 1
    assert link.stats["rx_range_epoch_step"] >= 1


@pytest.mark.network
def test_signed_link_rejects_unsigned_and_forged_frames_and_survives_a_far_future_forgery(rig):
    link, ap, sp = rig(key=KEY)
    # the genuine autopilot's socket is the one the spoofer forges from (source-address spoofing is
    # possible on a shared network): signing is what stops it
    forger = mav.MAVLink(ap, srcSystem=1, srcComponent=1)
    streamer = _take_control(link, ap)
    try:
        for _ in range(5):
            forger.send(forger.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, LOITER, 4))
        enable_signing(forger, bytes(32 * [9]), 0, time.time() + 3.0e8)   # wrong key, ~10 years ahead
        for _ in range(5):
            forger.send(forger.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, LOITER, 4))
        time.sleep(1.0)
        assert link.stats["rx_sig_unsigned"] >= 5 and link.stats["rx_sig_bad_signature"] >= 5
        assert link.in_control and not link.offboard_lost_to_other and streamer.running
        assert link.telemetry().heartbeat_age_s < 0.5                     # the genuine sender still heard
        # what we send is signed, and verifies with the vehicle's key
        v = Verifier(KEY)
        sps = [m for m in ap.received if m.get_type() == "SET_ATTITUDE_TARGET"][-20:]
        assert sps and {v.verify(m.get_msgbuf(), time.time()) for m in sps} == {Verdict.OK}
    finally:
        streamer.stop()


def _late_frames(ap, behind_s):
    """Genuine frames (the vehicle's key, its socket) stamped ``behind_s`` in the past, as a link that
    reorders delivers them after newer ones: a heartbeat in another mode and an older position."""
    late = mav.MAVLink(ap, srcSystem=1, srcComponent=1)
    enable_signing(late, KEY, 0, 0.0)
    late.signing.timestamp = int(ap.tx.signing.timestamp) - int(behind_s * 100_000)   # behind the newest sent
    frames = [late.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                    mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LOITER, 4).pack(late),
              late.local_position_ned_encode(ap.tb_ms() - int(behind_s * 1000), 9.0, 9.0, -9.0, 0, 0, 0).pack(late)]
    return frames


@pytest.mark.network
@pytest.mark.parametrize("window_s", [0.0, 0.5])
def test_reordered_signed_frames_prove_the_link_alive_but_never_overwrite_newer_state(rig, window_s):
    link, ap, sp = rig(key=KEY, reorder_window_s=window_s)
    streamer = _take_control(link, ap)
    try:
        frames = _late_frames(ap, 0.2)
        for f in frames:
            ap.write(f)
        time.sleep(0.3)
        if window_s:
            assert link.stats["rx_reordered"] == 2 and not link.stats["rx_sig_replayed"]
        else:      # the MAVLink rule: strictly increasing timestamps; a reordered frame is lost
            assert link.stats["rx_sig_replayed"] == 2 and not link.stats["rx_reordered"]
        # neither the older heartbeat's mode nor the older position is believed
        assert link.in_control and not link.offboard_lost_to_other and streamer.running
        assert np.allclose(link.telemetry().pos_ned_m, [1.0, 2.0, -3.0])
        before = link.stats["rx_sig_replayed"]
        for f in frames:                   # the same frames again: a replay, refused with any window
            ap.write(f)
        for f in _late_frames(ap, 0.9):    # older than the window
            ap.write(f)
        time.sleep(0.3)
        assert link.stats["rx_sig_replayed"] == before + 4
    finally:
        streamer.stop()


@pytest.mark.network
def test_a_reordered_heartbeat_newer_than_the_last_heartbeat_is_believed(rig):
    """Over a jittery link a heartbeat is often overtaken by telemetry sent after it: it is still the newest
    heartbeat, so its mode is believed (a HOLD or a failsafe mode must not go unseen)."""
    link, ap, sp = rig(key=KEY, reorder_window_s=0.5)
    streamer = _take_control(link, ap)
    try:
        ap._stop.set()                     # the autopilot's own heartbeats stop; its telemetry goes on
        ap.thread.join(1)
        with ap.tx._send_lock:                        # the telemetry thread still sends through it
            gap_ts = int(ap.tx.signing.timestamp) + 500   # a timestamp left unused by the autopilot's encoder ...
            ap.tx.signing.timestamp += 1000
        time.sleep(0.2)                               # ... which then sends telemetry stamped after it
        late = mav.MAVLink(ap, srcSystem=1, srcComponent=1)
        enable_signing(late, KEY, 0, 0.0)
        late.signing.timestamp = gap_ts      # newer than the last heartbeat, older than the newest telemetry
        ap.write(late.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                       mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LOITER, 4).pack(late))
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and not link.offboard_lost_to_other:
            time.sleep(0.05)
        assert link.offboard_lost_to_other, (dict(link.stats), link.telemetry())   # the new mode was seen
    finally:
        streamer.stop()


@pytest.mark.network
def test_a_reordered_heartbeat_keeps_the_link_alive(rig):
    link, ap, sp = rig(key=KEY, reorder_window_s=0.5)
    link.connect(3.0)
    ap._stop.set()                         # the autopilot's own heartbeats stop ...
    ap.thread.join(1)
    deadline = time.monotonic() + 2.5      # ... but late ones keep arriving, each after a newer frame
    while time.monotonic() < deadline:
        ap.write(_late_frames(ap, 0.1)[0])
        time.sleep(0.3)
    assert not link.link_lost and link.telemetry().heartbeat_age_s < 0.5
    assert link.stats["rx_reordered"] >= 5


@pytest.mark.network
def test_signed_link_never_pins_an_unsigned_sender(rig):
    port = free_udp_ports(1)[0]
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", source_system=200, link_loss_s=1.0, signing=SigningSettings(KEY))
    ap = Autopilot(port, key=None)        # an unsigned "autopilot": e.g. a spoofer that got there first
    try:
        time.sleep(0.8)
        assert link.pinned_endpoint is None and link.target_system is None
        assert link.stats["rx_sig_unsigned"] > 5
        with pytest.raises(ConnectTimeout, match="rx_sig_unsigned .*mavsign provision"):
            link.connect(0.3)
    finally:
        link.close()
        ap.close()


def test_stamp_keeps_a_signed_encoder_at_the_wall_clock():
    class Sink:
        def write(self, b):
            pass
    m = mav.MAVLink(Sink(), 1, 1)
    enable_signing(m, KEY, 0, 1_700_000_000.0)
    stamp(m, 1_700_000_100.0)
    assert m.signing.timestamp == int((1_700_000_100.0 - 1_420_070_400) * 100_000)


def _reframe(frame: bytes, payload: bytes, crc_extra: int) -> bytes:
    """A MAVLink 2 frame with ``payload`` instead of its own and a valid CRC (what a forger can make)."""
    from pymavlink.mavutil import x25crc
    hdr = bytearray(frame[:10])
    hdr[1] = len(payload)
    body = bytes(hdr) + payload
    crc = x25crc(body[1:])
    crc.accumulate(bytes([crc_extra]))
    return body + crc.crc.to_bytes(2, "little")


@pytest.mark.network
def test_random_field_values_with_valid_crc_never_crash_the_link_or_reach_telemetry():
    """Every message type the link reads, with random payload bytes (NaN, inf, huge values) and a correct CRC,
    from the pinned endpoint: nothing raises, nothing non-finite or impossible reaches the telemetry."""
    rng = np.random.default_rng(1)
    port = free_udp_ports(1)[0]
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", source_system=200, link_loss_s=3.0)
    ap = Autopilot(port)
    try:
        link.connect(3.0)
        addr = ap.sock.getsockname()
        enc = mav.MAVLink(None, 1, 1)
        samples = [enc.local_position_ned_encode(1, 0, 0, 0, 0, 0, 0), enc.attitude_quaternion_encode(1, 1, 0, 0, 0, 0, 0, 0),
                   enc.system_time_encode(1, 1), enc.home_position_encode(0, 0, 0, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0),
                   enc.global_position_int_encode(1, 0, 0, 0, 0, 0, 0, 0, 0), enc.extended_sys_state_encode(0, 1),
                   enc.heartbeat_encode(2, 12, 0, 0, 0), enc.param_value_encode(b"X", 1.0, 9, 1, 0),
                   enc.command_ack_encode(400, 0, 0, 0, 200, 191)]
        for _ in range(400):
            for m in samples:
                frame = bytes(m.pack(enc))
                n = m.unpacker.size
                payload = bytes(rng.integers(0, 256, n, dtype=np.uint8))
                link._on_datagram(_reframe(frame, payload, m.crc_extra), addr)
        tel = link.telemetry()
        assert link.stats["rx_handler_errors"] == 0 and link.stats["rx_range_dropped"] > 100
        lim = link.limits
        assert tel.pos_ned_m is not None and np.isfinite(tel.pos_ned_m).all()
        assert np.abs(tel.pos_ned_m).max() <= lim.pos_max_m and np.linalg.norm(tel.vel_ned_mps) <= lim.speed_max_mps
        if tel.quat_wxyz is not None:
            assert abs(np.linalg.norm(tel.quat_wxyz) - 1) <= lim.quat_norm_tol
        vt = link.vehicle_time_unix_s()
        # never skewed: the clock is either the true one or, after the fuzz's own near-zero boot times from
        # the pinned address looked like a reboot, unknown until the next plausible SYSTEM_TIME
        assert vt is None or abs(vt - time.time()) < 2.0
        assert link._rx_thread.is_alive()
    finally:
        link.close()
        ap.close()


@pytest.mark.network
def test_a_real_reboot_is_recognised_and_vehicle_time_recovers(rig):
    link, ap, sp = rig()
    link.connect(3.0)
    assert link.wait_for(lambda t: link.vehicle_time_unix_s() is not None, 3.0) is not None
    time.sleep(0.5)
    ap.t0, ap.tb_offset_s = time.monotonic(), 0.0          # the autopilot reboots: time_boot_ms from 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < 4.0 and not link.stats["rx_reboots"]:
        time.sleep(0.05)
    assert link.stats["rx_reboots"] == 1
    assert link.wait_for(lambda t: t.pos_age_s < 0.1 and t.time_boot_s is not None and t.time_boot_s < 10.0, 2.0)
    vt = None
    t1 = time.monotonic()
    while time.monotonic() - t1 < 3.0 and vt is None:
        vt = link.vehicle_time_unix_s()
        time.sleep(0.05)
    assert vt is not None and abs(vt - time.time()) < 0.5   # re-anchored on the new boot's SYSTEM_TIME
