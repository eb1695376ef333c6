"""The companion's MAVLink link: against a scripted fake autopilot and against the simulator process."""
import math
import os
import signal
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from companion.core.elements import TrajState
from companion.onboard.mavlink_link import (Autopilot, CommandRejected, CommandTimeout, FlightMode, LandedState, MavlinkLink,
                                    ModeNotConfirmed, MavResult,
                                    OffboardNotReady, ParamError, Px4MainMode, SetpointInvalid, SetpointStreamer,
                                    StopReason, decode_px4_mode, parse_url)
from companion.onboard.setpoint import SetpointController
from conftest import free_udp_ports
from simharness import start_sim, stop_and_read_truth


# -- pure helpers ------------------------------------------------------------------------------------
def test_px4_mode_decoding():
    assert decode_px4_mode((3 << 24) | (4 << 16)) == (Px4MainMode.AUTO, 3, FlightMode.HOLD)
    assert decode_px4_mode(6 << 16) == (Px4MainMode.OFFBOARD, 0, FlightMode.OFFBOARD)
    assert decode_px4_mode((6 << 24) | (4 << 16))[2] == FlightMode.LAND
    assert decode_px4_mode((2 << 24) | (4 << 16))[2] == FlightMode.TAKEOFF
    assert decode_px4_mode(99 << 16)[2] == FlightMode.UNKNOWN


def test_url_parsing():
    assert parse_url("udpin:127.0.0.1:14540") == ("udpin", "127.0.0.1", 14540)
    assert parse_url("udpout:10.0.0.2:14580") == ("udpout", "10.0.0.2", 14580)
    assert parse_url("tcp:127.0.0.1:5760") == ("tcp", "127.0.0.1", 5760)   # ArduPilot SITL's SERIAL0
    for bad in ("tcp:1.2.3.4", "tcp::5760", "udpin:127.0.0.1", "udpin::5", "udpin:h:99999"):
        with pytest.raises(ValueError):
            parse_url(bad)


# -- a scripted fake autopilot (fast, no sim) --------------------------------------------------------
class _OneSender(mav.MAVLink):
    """pymavlink stamps a frame (sequence, signing timestamp) and writes it without a lock; the fake's threads
    share one encoder, so without this two frames could leave in the opposite order of their stamps, which a
    real autopilot's single sender never does (a signed link then rightly calls the later one a replay)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._send_lock = threading.Lock()

    def send(self, mavmsg, force_mavlink1=False):
        with self._send_lock:
            super().send(mavmsg, force_mavlink1=force_mavlink1)


class FakeAutopilot:
    """A socket that speaks as sysid 1 compid 1 and records what it receives."""

    def __init__(self, link_port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.dest = ("127.0.0.1", link_port)
        self.tx = _OneSender(self, srcSystem=1, srcComponent=1)
        self.rx = mav.MAVLink(None)
        self.rx.robust_parsing = True
        self.received = []
        self.custom_mode = (3 << 24) | (4 << 16)
        self.base_mode = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        self.on_command = None
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def write(self, buf):
        self.sock.sendto(buf, self.dest)

    def heartbeat(self):
        self.tx.send(self.tx.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, self.base_mode,
                                              self.custom_mode, mav.MAV_STATE_STANDBY))

    def _run(self):
        next_hb = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_hb:
                self.heartbeat()
                next_hb = time.monotonic() + 0.2
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            for m in self.rx.parse_buffer(data) or []:
                self.received.append(m)
                if m.get_type() == "COMMAND_LONG" and self.on_command:
                    self.on_command(m)

    def ack(self, cmd, result, to):
        self.tx.send(self.tx.command_ack_encode(cmd, result, 0, 0, to.get_srcSystem(), to.get_srcComponent()))

    def close(self):
        self._stop.set()
        self.thread.join(1)
        self.sock.close()


@pytest.fixture
def fake():
    port = free_udp_ports(1)[0]
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", source_system=200, link_loss_s=1.0)
    ap = FakeAutopilot(port)
    try:
        yield link, ap
    finally:
        link.close()
        ap.close()


def test_final_ack_wins_for_set_mode_like_px4(fake):
    """PX4 acks DO_SET_MODE twice (ACCEPTED, then the real verdict): the last one counts."""
    link, ap = fake
    link.connect(3.0)

    def two_acks(m):
        if m.command == mav.MAV_CMD_DO_SET_MODE:
            ap.ack(m.command, mav.MAV_RESULT_ACCEPTED, m)
            time.sleep(0.1)
            ap.ack(m.command, mav.MAV_RESULT_TEMPORARILY_REJECTED, m)
        else:
            ap.ack(m.command, mav.MAV_RESULT_ACCEPTED, m)
    ap.on_command = two_acks
    assert link.command_long(mav.MAV_CMD_DO_SET_MODE, (1, 4, 3)) == MavResult.TEMPORARILY_REJECTED
    assert link.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, (1,)) == MavResult.ACCEPTED
    # accepted but the heartbeat never shows OFFBOARD: not counted as done
    ap.on_command = lambda m: ap.ack(m.command, mav.MAV_RESULT_ACCEPTED, m)
    ap.base_mode |= mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert link.wait_for(lambda t: t.armed, 1.0) is not None
    streamer = SetpointStreamer(link, 50.0, lambda t: SetpointController().hover_setpoint(0.0)).start()
    time.sleep(0.5)
    try:
        with pytest.raises(ModeNotConfirmed, match="OFFBOARD"):
            link.start_offboard(timeout_s=0.6, min_stream_s=0.3)
    finally:
        streamer.stop()
    assert not link.in_control


def test_retransmits_until_acked_and_ignores_acks_for_others(fake):
    link, ap = fake
    link.connect(3.0)
    seen = []

    def late(m):
        seen.append(m.confirmation)
        if len(seen) == 1:
            ap.tx.send(ap.tx.command_ack_encode(m.command, 0, 0, 0, 77, 191))   # for someone else
        if len(seen) == 2:
            ap.ack(m.command, mav.MAV_RESULT_DENIED, m)
    ap.on_command = late
    assert link.command_long(400, (1,), timeout_s=2.0, retries=3) == MavResult.DENIED
    assert seen[:2] == [0, 1]
    assert link.stats["rx_ack_for_other"] >= 1


def test_a_land_whose_acks_are_all_lost_is_done_when_the_heartbeat_shows_land(fake):
    """Over a lossy link (issue 12, 20 % loss each way) the autopilot may land while every ACK is lost: the
    heartbeat's mode is the confirmation. With the effect unseen it is still a timeout, and a refusal is
    still a refusal."""
    link, ap = fake
    link.connect(3.0)
    land_mode = (6 << 24) | (4 << 16)

    def lands_silently(m):
        if m.command == mav.MAV_CMD_NAV_LAND:
            ap.custom_mode = land_mode            # takes effect; the ACK is "lost"
    ap.on_command = lands_silently
    link.land(timeout_s=1.0)
    assert link.telemetry().mode == FlightMode.LAND
    assert link.stats[f"cmd_{mav.MAV_CMD_NAV_LAND}_ack_lost_effect_seen"] == 1

    ap.custom_mode = (3 << 24) | (4 << 16)        # loiter again; now nothing happens and nothing answers
    assert link.wait_for(lambda t: t.mode != FlightMode.LAND, 2.0) is not None
    ap.on_command = lambda m: None
    with pytest.raises(CommandTimeout):
        link.land(timeout_s=0.6)
    ap.on_command = lambda m: ap.ack(m.command, mav.MAV_RESULT_DENIED, m)
    with pytest.raises(CommandRejected):
        link.land(timeout_s=0.6)


def test_drop_counts_can_be_read_while_the_receive_thread_adds_counters(fake):
    """The publisher reads the drop counters while the receive thread creates new ones (a new kind of drop):
    reading never fails (it once ended a leader's publisher thread)."""
    link, _ = fake
    stop = threading.Event()

    def new_counters():
        i = 0
        while not stop.is_set():
            if i < 20_000:                          # new counters: the dict grows
                link.stats[f"rx_sig_test_{i}"] += 1
            else:                                   # then one comes and goes: it keeps changing size
                link.stats["rx_sig_test_tmp"] += 1
                del link.stats["rx_sig_test_tmp"]
            i += 1

    t = threading.Thread(target=new_counters, daemon=True)
    t.start()
    try:
        end = time.monotonic() + 0.5
        reads = 0
        while time.monotonic() < end:
            assert all(v >= 1 for v in link.drop_counts().values())
            reads += 1
    finally:
        stop.set()
        t.join(1.0)
    assert reads > 0 and len(link.drop_counts()) > 100


def test_send_attitude_target_validates_and_sends_nothing_when_bad(fake):
    link, ap = fake
    link.connect(3.0)
    for q, thr in [([math.nan, 0, 0, 0], 0.5), ([1, 1, 0, 0], 0.5), ([1, 0, 0, 0], 1.2), ([1, 0, 0, 0], -0.1),
                   ([1, 0, 0, 0], math.inf), ([1, 0, 0], 0.5)]:
        with pytest.raises(SetpointInvalid):
            link.send_attitude_target(q, thr)
    with pytest.raises(SetpointInvalid):
        link.send_attitude_target([1, 0, 0, 0], 0.5, body_rates=[0, math.nan, 0])
    link.send_attitude_target([1, 0, 0, 0], 0.4)
    link.send_attitude_target([1, 0, 0, 0], 0.4, body_rates=[0.0, 0.0, 0.3])
    time.sleep(0.3)
    sps = [m for m in ap.received if m.get_type() == "SET_ATTITUDE_TARGET"]
    assert len(sps) == 2
    assert sps[0].type_mask == 7 and sps[0].thrust == pytest.approx(0.4) and sps[1].type_mask == 0
    assert sps[1].body_yaw_rate == pytest.approx(0.3)
    assert sps[0].target_system == 1 and sps[0].target_component == 1
    assert sps[0].get_srcSystem() == 200 and sps[0].get_srcComponent() == 191
    # time_boot_ms from the link's monotonic clock: small, non-decreasing, not an epoch
    assert 0 <= sps[0].time_boot_ms <= sps[1].time_boot_ms < 60_000


@pytest.mark.slow
def test_heartbeat_only_while_healthy_and_link_loss(fake):
    link, ap = fake
    link.connect(3.0)
    time.sleep(1.2)
    assert not [m for m in ap.received if m.get_type() == "HEARTBEAT"]
    link.healthy.set()
    time.sleep(1.3)
    hbs = [m for m in ap.received if m.get_type() == "HEARTBEAT"]
    assert 1 <= len(hbs) <= 3
    assert hbs[0].type == mav.MAV_TYPE_ONBOARD_CONTROLLER and hbs[0].autopilot == mav.MAV_AUTOPILOT_INVALID
    link.healthy.clear()
    n = len([m for m in ap.received if m.get_type() == "HEARTBEAT"])
    ap.close()   # the autopilot goes silent
    t0 = time.monotonic()
    assert link.wait_for(lambda t: link.link_lost, 3.0) is not None
    assert time.monotonic() - t0 <= 1.0 + 0.5
    assert len([m for m in ap.received if m.get_type() == "HEARTBEAT"]) == n


# -- against the simulator ---------------------------------------------------------------------------

NEEDED = {mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
          mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0, mav.MAVLINK_MSG_ID_SYSTEM_TIME: 2.0}


@pytest.fixture
def simlink(procs):
    """A sim (1 vehicle, real time) with a known local port and a connected link."""
    sim_port = free_udp_ports(1)[0]
    proc, ports, truth = start_sim(procs, 1, "--local-port-base", str(sim_port), speedup=1.0)
    link = MavlinkLink(f"udpin:127.0.0.1:{ports[0]}", source_system=200, source_component=191,
                       link_loss_s=3.0)
    try:
        link.connect(10.0)
        yield link, proc, truth, procs, sim_port
    finally:
        link.close()


@pytest.mark.network
def test_connect_intervals_params_and_garbage(simlink):
    link, proc, truth, procs, sim_port = simlink
    tel = link.telemetry()
    assert link.target_system == 1 and tel.autopilot == Autopilot.PX4
    assert tel.mode == FlightMode.HOLD and not tel.armed   # boots disarmed in AUTO.LOITER
    assert link.request_intervals(NEEDED) == {mid: MavResult.ACCEPTED for mid in NEEDED}
    # PX4 keeps its heartbeat at 1 Hz: not accepted, reported (and raised when strict)
    res = link.request_intervals({mav.MAVLINK_MSG_ID_HEARTBEAT: 5.0}, strict=False)
    assert res[mav.MAVLINK_MSG_ID_HEARTBEAT] != MavResult.ACCEPTED
    with pytest.raises(CommandRejected):
        link.request_intervals({mav.MAVLINK_MSG_ID_HEARTBEAT: 5.0})
    params = link.read_params(["MPC_THR_HOVER", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MAV_SYS_ID"])
    assert params["MPC_THR_HOVER"] == pytest.approx(0.5)
    assert params["COM_OF_LOSS_T"] == pytest.approx(1.0)
    assert params["COM_OBL_RC_ACT"] == 0.0 and params["MAV_SYS_ID"] == 1.0   # INT32, bytewise
    with pytest.raises(ParamError) as err:
        link.read_params(["MPC_THR_HOVER", "NO_SUCH_PARAM"], timeout_s=0.5, retries=1)
    assert err.value.missing == ["NO_SUCH_PARAM"] and "MPC_THR_HOVER" in err.value.got
    # telemetry: position, attitude, landed state, vehicle time (sim epoch = wall clock at start)
    tel = link.wait_for(lambda t: t.vehicle_time_unix_s is not None and t.landed_state != LandedState.UNDEFINED,
                        3.0)
    assert tel is not None
    assert tel.landed_state == LandedState.ON_GROUND and tel.pos_age_s < 0.2
    assert np.linalg.norm(tel.quat_wxyz) == pytest.approx(1.0, abs=1e-6)
    assert abs(tel.vehicle_time_unix_s - time.time()) < 1.0
    # between messages the vehicle clock extrapolates: within a few ms of the snapshot's own value
    now_vt = link.vehicle_time_unix_s()
    assert abs(now_vt - time.time()) < 0.5
    # (its rate against the local clock is a wall-clock ratio and depends on load: the fit itself is tested
    # with synthetic times in test_vehicle_clock.py) it never runs backwards and stays ahead of the snapshot
    later_vt = link.vehicle_time_unix_s()
    assert tel.vehicle_time_unix_s <= now_vt <= later_vt and math.isfinite(link.vehicle_clock.rate)
    # malformed input from someone on our port: counted, never a crash
    g = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    port = link.sock.getsockname()[1]
    rng = np.random.default_rng(0)
    for k in range(50):
        junk = bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8))
        g.sendto((b"\xfd" + junk) if k % 2 else junk, ("127.0.0.1", port))
    g.close()
    time.sleep(0.5)
    assert link.stats["rx_malformed"] > 0
    assert link.telemetry().heartbeat_age_s < 1.5 and link.read_params(["COM_OF_LOSS_T"])
    assert link.stats["rx_handler_errors"] == 0
    # the companion heartbeat reaches the vehicle only while healthy
    link.healthy.set()
    time.sleep(1.2)
    truth_data = stop_and_read_truth(procs, proc, truth)
    assert truth_data["vehicles_detail"][0]["stats"].get("rx_heartbeats", 0) >= 1


def hover_callback(link, ctrl, target_ned, yaw, log=None):
    last = {"t": None}

    def cb(t_s):
        tel = link.telemetry()
        if tel.pos_ned_m is None or tel.pos_age_s > 0.5:
            return None   # stale: send nothing rather than fly on old data
        dt = 0.02 if last["t"] is None else t_s - last["t"]
        last["t"] = t_s
        ref = TrajState(t_s, target_ned, np.zeros(3), np.zeros(3), yaw, 0.0)
        out = ctrl.step(t_s, dt, ref, tel.pos_ned_m, tel.vel_ned_mps, tel.quat_wxyz)
        if log is not None:
            log.append((t_s, tel.pos_ned_m.copy()))
        return out
    return cb


def fly_to_hover(link, alt_m=None, timeout_s=20.0):
    link.request_intervals(NEEDED)
    deadline = time.monotonic() + 10
    while True:   # prearm (home) becomes valid shortly after boot
        try:
            link.arm()
            break
        except CommandRejected:
            assert time.monotonic() < deadline
            time.sleep(0.3)
    link.takeoff(alt_m)   # None: NaN, PX4 uses MIS_TAKEOFF_ALT (2.5 m)
    alt = 2.5 if alt_m is None else alt_m
    assert link.wait_for(lambda t: t.mode == FlightMode.TAKEOFF, 2.0) is not None
    tel = link.wait_for(lambda t: t.mode == FlightMode.HOLD and t.landed_state == LandedState.IN_AIR
                        and t.pos_ned_m is not None, timeout_s)
    assert tel is not None, "takeoff did not end in hold in the air"
    assert -tel.pos_ned_m[2] == pytest.approx(alt, abs=0.25)
    return tel


@pytest.mark.network
def test_offboard_refused_before_the_stream_and_nothing_sent(simlink):
    link, proc, truth, procs, _ = simlink
    with pytest.raises(OffboardNotReady, match="not armed"):
        link.start_offboard()
    deadline = time.monotonic() + 10
    while True:   # prearm (home) becomes valid shortly after boot
        try:
            link.arm()
            break
        except CommandRejected:
            assert time.monotonic() < deadline
            time.sleep(0.3)
    with pytest.raises(OffboardNotReady, match="stream"):
        link.start_offboard()
    # half a second of stream is not enough either
    streamer = SetpointStreamer(link, 50.0, lambda t: SetpointController().hover_setpoint(0.0)).start()
    time.sleep(0.5)
    with pytest.raises(OffboardNotReady, match="stream"):
        link.start_offboard()
    streamer.stop()
    assert streamer.stop_reason == StopReason.STOPPED, streamer.stats()
    data = stop_and_read_truth(procs, proc, truth)
    stats = data["vehicles_detail"][0]["stats"]
    assert not [k for k in stats if k.startswith("cmd_176")], stats
    assert stats["rx_setpoints"] >= 20


@pytest.mark.network
@pytest.mark.slow
def test_full_sequence_hold_position_in_offboard_then_land(simlink, record_property):
    link, proc, truth, procs, _ = simlink
    tel = fly_to_hover(link)
    target = tel.pos_ned_m.copy()
    yaw = math.atan2(2 * (tel.quat_wxyz[0] * tel.quat_wxyz[3]), 1 - 2 * tel.quat_wxyz[3] ** 2)
    hover = link.read_params(["MPC_THR_HOVER"])["MPC_THR_HOVER"]
    ctrl = SetpointController(hover_thrust_frac=hover)
    trace = []
    streamer = SetpointStreamer(link, 50.0, hover_callback(link, ctrl, target, yaw, trace)).start()
    time.sleep(1.2)
    link.start_offboard()
    assert link.in_control and link.telemetry().mode == FlightMode.OFFBOARD
    t_on = time.monotonic()
    time.sleep(5.0)
    assert link.telemetry().mode == FlightMode.OFFBOARD and not link.offboard_lost_to_other
    errs = [np.linalg.norm(p - target) for t, p in trace if t >= t_on]
    assert len(errs) > 200
    assert max(errs) < 0.2, f"max position error {max(errs):.3f} m"
    link.land()
    assert not link.offboard_lost_to_other   # we left deliberately
    streamer.stop()
    st = streamer.stats()
    record_property("streamer", repr(st))   # plain text: test reports cross processes (pytest-xdist)
    print(f"streamer: {st}; hold max err {max(errs):.3f} m")
    assert st.rate_hz >= 49.5 and st.errors == 0 and math.isfinite(st.jitter_p99_ms)
    tel = link.wait_for(lambda t: not t.armed, 15.0)
    assert tel is not None and tel.landed_state == LandedState.ON_GROUND
    # after the disarm PX4 may show OFFBOARD again: we are not in control
    assert not link.in_control


@pytest.mark.network
@pytest.mark.slow
def test_link_loss_stops_the_streamer(simlink):
    link, proc, truth, procs, _ = simlink
    ctrl = SetpointController()
    stops = []
    streamer = SetpointStreamer(link, 50.0, lambda t: ctrl.hover_setpoint(0.0), on_stop=stops.append).start()
    time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGSTOP)
    t0 = time.monotonic()
    try:
        assert link.wait_for(lambda t: link.link_lost, link.link_loss_s + 1.0) is not None
        elapsed = time.monotonic() - t0
        assert elapsed <= link.link_loss_s + 0.5
        time.sleep(0.1)
        assert streamer.stop_reason == StopReason.LINK_LOST and stops == [StopReason.LINK_LOST]
        sent = streamer.stats().sent
    finally:
        os.killpg(proc.pid, signal.SIGCONT)
    # the link comes back, the streamer stays stopped (latched): nothing more is sent
    assert link.wait_for(lambda t: not link.link_lost, 3.0) is not None
    time.sleep(0.3)
    assert streamer.stats().sent == sent and not streamer.running
    # a killed vehicle is a lost link too
    os.killpg(proc.pid, signal.SIGKILL)
    t0 = time.monotonic()
    assert link.wait_for(lambda t: link.link_lost, link.link_loss_s + 1.0) is not None
    assert time.monotonic() - t0 <= link.link_loss_s + 0.5


@pytest.mark.network
@pytest.mark.slow
def test_a_simulator_slower_than_real_time_stretches_the_link_loss_wait_up_to_its_maximum(procs):
    """At half real time the simulator's 1 Hz heartbeat comes every 2 s: link loss waits link_loss_s of
    its time (here 3 s -> 6 s local, the maximum), so a slow simulator is not a lost link; a stopped one
    still is."""
    proc, ports, _ = start_sim(procs, 1, speedup=0.5)
    link = MavlinkLink(f"udpin:127.0.0.1:{ports[0]}", source_system=200, link_loss_s=3.0, link_loss_max_s=6.0)
    try:
        link.connect(10.0)
        link.request_intervals({mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 20.0, mav.MAVLINK_MSG_ID_SYSTEM_TIME: 2.0},
                               strict=False)
        assert link.wait_for(lambda t: abs(link.vehicle_clock.rate - 0.5) < 0.05, 8.0) is not None, \
            link.vehicle_clock.rate
        t_end = time.monotonic() + 4.0             # heartbeats 2 s apart: never lost
        while time.monotonic() < t_end:
            assert not link.link_lost
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        try:
            assert link.wait_for(lambda t: link.link_lost, 8.0) is not None
            assert 6.0 - 2.1 <= time.monotonic() - t0 <= 6.0 + 0.5   # 6 s after the last heartbeat
        finally:
            os.killpg(proc.pid, signal.SIGCONT)
    finally:
        link.close()


@pytest.mark.network
@pytest.mark.slow
def test_mode_taken_by_someone_else_stops_commanding(simlink):
    link, proc, truth, procs, sim_port = simlink
    tel = fly_to_hover(link, alt_m=3.2)   # param 7 = home AMSL + 3.2 m
    ctrl = SetpointController(hover_thrust_frac=0.5)
    streamer = SetpointStreamer(link, 50.0, hover_callback(link, ctrl, tel.pos_ned_m.copy(), 0.0)).start()
    time.sleep(1.2)
    link.start_offboard()
    time.sleep(0.5)
    # a second client (a GCS) switches to AUTO.LOITER
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sim_port}", source_system=250, source_component=190)
    try:
        gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0)
        t0 = time.monotonic()
        assert link.wait_for(lambda t: link.offboard_lost_to_other, 3.0) is not None
        assert time.monotonic() - t0 < 1.5
        time.sleep(0.1)
        assert streamer.stop_reason == StopReason.CONTROL_TAKEN and not link.in_control
        sent = streamer.stats().sent
        time.sleep(0.5)
        assert streamer.stats().sent == sent
        assert link.telemetry().mode == FlightMode.HOLD   # nobody fought the pilot
        # a new streamer would stop at once until the service acknowledges the loss
        again = SetpointStreamer(link, 50.0, lambda t: SetpointController().hover_setpoint(0.0)).start()
        time.sleep(0.1)
        assert again.stop_reason == StopReason.CONTROL_TAKEN and again.stats().sent == 0
        link.reset_control()
        assert not link.offboard_lost_to_other and not link.in_control
    finally:
        gcs.close()
    data = stop_and_read_truth(procs, proc, truth)
    assert data["vehicles_detail"][0]["final_mode"] == "LOITER"


@pytest.mark.network
def test_tlog_records_both_directions_and_pymavlink_reads_it(procs, tmp_path):
    from pymavlink import mavutil as _mu
    proc, ports, truth = start_sim(procs, 1, speedup=1.0)
    tlog = tmp_path / "uav1.tlog"
    link = MavlinkLink(f"udpin:127.0.0.1:{ports[0]}", source_system=201, tlog_path=tlog)
    try:
        link.connect(10.0)
        link.read_params(["MPC_THR_HOVER"])
        time.sleep(0.5)
    finally:
        link.close()
    log_reader = _mu.mavlink_connection(str(tlog))
    types, sources = set(), set()
    while True:
        m = log_reader.recv_match()
        if m is None:
            break
        types.add(m.get_type())
        sources.add((m.get_srcSystem(), m.get_srcComponent()))
    log_reader.close()
    assert {"HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "PARAM_VALUE", "PARAM_REQUEST_READ"} <= types
    assert (1, 1) in sources and (201, 191) in sources   # vehicle's frames and ours


def test_serial_link_over_a_pty_connects_and_sends_our_heartbeat():
    """A serial line (here a pseudo-terminal pair) is a byte stream: frames split across reads still parse."""
    master, slave = os.openpty()
    dev = os.ttyname(slave)
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    stop = threading.Event()

    def autopilot():
        while not stop.is_set():
            frame = enc.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                         mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3 << 24 | 4 << 16,
                                         mav.MAV_STATE_STANDBY).pack(enc)
            os.write(master, frame[:5])      # split every frame in two writes
            time.sleep(0.01)
            os.write(master, frame[5:])
            time.sleep(0.1)

    t = threading.Thread(target=autopilot, daemon=True)
    t.start()
    link = MavlinkLink(f"serial:{dev}:115200", source_system=7)
    try:
        tel = link.connect(5.0)
        assert tel.autopilot == Autopilot.PX4 and tel.mode == FlightMode.HOLD
        link.healthy.set()
        rx = mav.MAVLink(None, 255, 0)
        rx.robust_parsing = True
        deadline, ours = time.monotonic() + 3.0, None
        while time.monotonic() < deadline and ours is None:
            import select as _select
            if _select.select([master], [], [], 0.2)[0]:
                for m in rx.parse_buffer(os.read(master, 4096)) or []:
                    if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191:
                        ours = m
        assert ours is not None and ours.type == mav.MAV_TYPE_ONBOARD_CONTROLLER and ours.get_srcSystem() == 7
    finally:
        stop.set()
        link.close()
        t.join(1)
        os.close(master)
        os.close(slave)


def test_unsupported_mavlink_url_is_refused():
    with pytest.raises(ValueError, match="expected tcp:HOST:PORT"):
        MavlinkLink("tcp:1.2.3.4", source_system=7)
    with pytest.raises(ValueError, match="expected udpin"):
        MavlinkLink("http://1.2.3.4:80", source_system=7)
