"""The simulator as a PX4-style vehicle, driven over real loopback UDP by pymavlink."""
import math
import os
import random
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav2

from conftest import ROOT, die_with_parent
from simharness import Client, armed, px4_mode, start_sim, stop_and_read_truth, takeoff

pytestmark = pytest.mark.network
ACCEPTED = mavutil.mavlink.MAV_RESULT_ACCEPTED
TEMP_REJECTED = mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED
REQUIRED_PARAMS = {"MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DISARM_LAND", "MPC_THR_HOVER",
                   "MAV_SYS_ID"}


@pytest.fixture
def sim1(procs):
    proc, ports, truth = start_sim(procs, 1, speedup=1.0)
    c = Client(ports[0])
    try:
        yield c, proc, truth, procs
    finally:
        c.close()


def test_identity_heartbeat_and_autopilot_version(sim1):
    c, *_ = sim1
    hb = c.heartbeat()
    assert hb.get_srcComponent() == 1
    assert hb.type == mavutil.mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not armed(hb)
    assert px4_mode(hb) == (4, 3)  # boots in AUTO.LOITER like PX4
    assert c.command(512, 148) == ACCEPTED
    av = c.recv("AUTOPILOT_VERSION")
    for cap in ("MAVLINK2", "SET_ATTITUDE_TARGET", "COMMAND_INT", "PARAM_ENCODE_BYTEWISE", "MISSION_INT"):
        assert av.capabilities & getattr(mavutil.mavlink, f"MAV_PROTOCOL_CAPABILITY_{cap}"), cap
    assert av.uid != 0
    assert c.command(31999) == mavutil.mavlink.MAV_RESULT_UNSUPPORTED
    # empty mission, timesync and FTP NAK
    c.m.mav.mission_request_list_send(1, 1)
    assert c.recv("MISSION_COUNT").count == 0
    c.m.mav.timesync_send(0, 12345)
    assert c.recv("TIMESYNC", cond=lambda t: t.ts1 == 12345).tc1 > 0
    c.m.mav.file_transfer_protocol_send(0, 1, 1, [7, 0, 0, 3] + [0] * 247)
    ftp = c.recv("FILE_TRANSFER_PROTOCOL")
    assert ftp.payload[3] == 129 and ftp.payload[0] == 8  # NAK, seq + 1


def test_parameters_are_complete_and_param_set_takes_effect(sim1):
    c, *_ = sim1
    c.m.mav.param_request_list_send(1, 1)
    seen = {}
    while True:
        pv = c.recv("PARAM_VALUE", timeout=2.0)
        if pv is None:
            break
        seen[pv.param_index] = pv
    count = next(iter(seen.values())).param_count
    assert sorted(seen) == list(range(count))
    names = {p.param_id for p in seen.values()}
    assert REQUIRED_PARAMS <= names
    by_name = {p.param_id: p for p in seen.values()}
    # INT32 parameters are bytewise encoded (PX4)
    sysid = by_name["MAV_SYS_ID"]
    assert sysid.param_type == mavutil.mavlink.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", sysid.param_value))[0] == 1
    assert by_name["MPC_THR_HOVER"].param_value == pytest.approx(0.5, abs=1e-3)
    c.m.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 4.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
    echo = c.recv("PARAM_VALUE", cond=lambda p: p.param_id == "MIS_TAKEOFF_ALT")
    assert echo.param_value == pytest.approx(4.0)
    c.m.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
    assert c.recv("PARAM_ERROR") is not None
    takeoff(c)
    lp = c.recv("LOCAL_POSITION_NED")
    assert -lp.z == pytest.approx(4.0, abs=0.25)   # the new takeoff altitude was used


def test_offboard_needs_a_stream_and_failsafe_engages_when_it_stops(sim1):
    c, proc, truth, procs = sim1
    c.m.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", struct.unpack("<f", struct.pack("<i", 5))[0],
                           mavutil.mavlink.MAV_PARAM_TYPE_INT32)
    assert c.recv("PARAM_VALUE", cond=lambda p: p.param_id == "COM_OBL_RC_ACT") is not None
    takeoff(c, alt=None)
    assert c.command(176, 1, 6) == TEMP_REJECTED           # no setpoint stream yet
    hb = c.heartbeat()
    assert px4_mode(hb) == (4, 3)
    for _ in range(30):
        c.attitude_sp(thrust=0.5)
        time.sleep(0.02)
    assert c.command(176, 1, 6) == ACCEPTED
    hb = c.wait_until("HEARTBEAT", lambda h: px4_mode(h) == (6, 0), 2.0, keep_streaming=lambda: c.attitude_sp())
    assert hb is not None
    # stream for a while, then stop: hold (COM_OBL_RC_ACT = 5) after COM_OF_LOSS_T = 1 s of sim time
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:
        c.attitude_sp(thrust=0.5)
        time.sleep(0.02)
    c.drain()
    t_last_ms = c.recv("ATTITUDE").time_boot_ms          # sim time at (just after) the last setpoint
    hb = c.wait_until("HEARTBEAT", lambda h: px4_mode(h) != (6, 0), 8.0)
    assert hb is not None and px4_mode(hb) == (4, 3) and armed(hb)
    t_fs_ms, texts = None, []                            # the mode change is announced at once
    while t_fs_ms is None or not any("Failsafe" in t for t in texts):
        m = c.recv(["ATTITUDE", "STATUSTEXT"], timeout=2.0)
        assert m is not None, texts
        if m.get_type() == "STATUSTEXT":
            texts.append(m.text)
        elif t_fs_ms is None:
            t_fs_ms = m.time_boot_ms
    # measured in sim time, so a loaded machine (a slow sim) does not change it
    assert 0.95 <= (t_fs_ms - t_last_ms) / 1e3 <= 1.1


def test_default_failsafe_is_rtl_and_ends_disarmed(procs):
    proc, ports, truth = start_sim(procs, 1, speedup=4.0)
    c = Client(ports[0])
    try:
        takeoff(c)
        for _ in range(20):
            c.attitude_sp(thrust=0.5)
            time.sleep(0.01)
        assert c.command(176, 1, 6) == ACCEPTED
        hb = c.wait_until("HEARTBEAT", lambda h: px4_mode(h) == (4, 5), 3.0)
        assert hb is not None                      # RTL with no RC (COM_OBL_RC_ACT = 0), like PX4
        hb = c.wait_until("HEARTBEAT", lambda h: not armed(h), 20.0)
        assert hb is not None                      # landed at home and auto-disarmed
        ext = c.recv("EXTENDED_SYS_STATE")
        assert ext.landed_state == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND
    finally:
        c.close()


def _frame(mav, msg) -> bytes:
    return msg.pack(mav)


def test_garbage_is_dropped_counted_and_survived(sim1):
    c, proc, truth, procs = sim1
    rng = random.Random(7)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target = next(iter(c.m.clients))
    try:
        enc = mav2.MAVLink(None, srcSystem=245, srcComponent=190)
        frames = [
            bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))) for _ in range(200)
        ]
        good = _frame(enc, enc.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        frames += [good[:k] for k in range(1, len(good))]                       # truncated frames
        frames += [b"\xfd" + bytes(rng.getrandbits(8) for _ in range(40)) for _ in range(100)]  # fake starts
        for f in frames:
            sock.sendto(f, target)
            time.sleep(0.0005)   # below the flood cap: each one is parsed and judged
        frames = []
        nan = float("nan")
        frames.append(_frame(enc, enc.set_attitude_target_encode(0, 1, 1, 7, [nan, 0, 0, 0], 0, 0, 0, 0.5)))
        frames.append(_frame(enc, enc.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, float("inf"))))
        frames.append(_frame(enc, enc.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 7.0)))
        frames.append(_frame(enc, enc.set_attitude_target_encode(0, 1, 1, 7, [0.2, 0, 0, 0], 0, 0, 0, 0.5)))
        frames.append(_frame(enc, enc.set_position_target_local_ned_encode(0, 1, 1, 1, 0, nan, 0, -2, 0, 0, 0,
                                                                              0, 0, 0, 0, 0)))
        frames.append(_frame(enc, enc.command_long_encode(99, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)))  # other system
        frames.append(_frame(enc, enc.command_long_encode(1, 1, 400, 0, nan, 0, 0, 0, 0, 0, 0)))
        for f in frames:
            sock.sendto(f, target)
            time.sleep(0.001)
        for _ in range(5000):                                                    # flood
            sock.sendto(b"\xfd\x09" + b"\x00" * 20, target)
        time.sleep(0.5)
        # still alive and answering; nothing non-finite reached the physics
        hb = c.heartbeat()
        assert hb is not None and not armed(hb)
        lp = c.recv("LOCAL_POSITION_NED")
        assert all(math.isfinite(v) for v in (lp.x, lp.y, lp.z, lp.vx, lp.vy, lp.vz))
        st = c.recv("STATUSTEXT", cond=lambda s: "Dropped" in s.text, timeout=7.0)
        assert st is not None
        assert c.command(400, 1) == ACCEPTED         # still obeys a good command
    finally:
        sock.close()
    data = stop_and_read_truth(procs, proc, truth)
    stats = data["vehicles_detail"][0]["stats"]
    assert stats.get("dropped_malformed", 0) + stats.get("dropped_flood", 0) > 100
    assert stats["dropped_invalid_setpoint"] >= 5
    assert stats["ignored_other_target"] >= 1
    assert stats.get("cmd_400_denied", 0) >= 1      # NaN arm parameter refused, not acted on


def run_cli(*args, timeout=30):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "sim", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT, env=env, preexec_fn=die_with_parent())


@pytest.mark.parametrize("content, needle", [
    ("[[vehicle]]\nname = 'a'\n", "vehicle[0].start: missing"),
    ("[[vehicle]]\nstart = [0, 0]\n", "vehicle[0].start: expected 3 finite numbers"),
    ("[[vehicle]]\nstart = [0, 0, 0]\nradius = 1\n", "unknown key(s) ['radius']"),
    ("[[vehicle]]\nstart = [0, 0, 0]\n[[obstacle]]\nmin = [0, 0, 0]\n", "obstacle[0].max: missing"),
    ("vehicle = [\n", "not valid TOML"),
    ("", "at least one vehicle"),
])
def test_bad_world_file_names_file_and_key_and_exits_nonzero(tmp_path, content, needle):
    f = tmp_path / "bad.toml"
    f.write_text(content)
    r = run_cli("--world", str(f), "--duration", "1")
    assert r.returncode == 2
    assert str(f) in r.stderr and needle in r.stderr


@pytest.mark.parametrize("args", [["--speedup", "-1"], ["--vehicles", "0"], ["--port-base", "70000"],
                                  ["--world", "/nonexistent/world.toml"], ["--port-base", "65535", "--vehicles", "3"]])
def test_bad_arguments_exit_nonzero_with_a_message(args):
    r = run_cli(*args, "--duration", "1")
    assert r.returncode == 2
    assert "error" in r.stderr


def test_do_set_mode_is_acked_twice_like_px4_and_hover_param_can_differ_from_physics(procs):
    proc, ports, truth = start_sim(procs, 1, "--thr-hover-param", "0.52")
    c = Client(ports[0])
    try:
        c.m.mav.param_request_read_send(1, 1, b"MPC_THR_HOVER", -1)
        assert c.recv("PARAM_VALUE", cond=lambda p: p.param_id == "MPC_THR_HOVER").param_value == pytest.approx(0.52)
        c.drain()
        c.m.mav.command_long_send(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)   # OFFBOARD without a stream
        first = c.recv("COMMAND_ACK", cond=lambda a: a.command == 176)
        second = c.recv("COMMAND_ACK", cond=lambda a: a.command == 176)
        assert (first.result, second.result) == (ACCEPTED, TEMP_REJECTED)
        assert px4_mode(c.heartbeat()) == (4, 3)
    finally:
        c.close()


def test_with_speedup_every_time_field_and_the_physics_follow_sim_time(procs):
    """At --speedup 5 the vehicle lives in sim time: every message's time field comes from one sim clock,
    telemetry rates are sim-time rates, and the physics integrates in it (the climb's velocities integrate
    to its position change on the time_boot_ms axis). How fast sim time runs against the wall clock is a
    benchmark (``./scripts/bench --only speedup``), not a test: it depends on the machine's load."""
    proc, ports, truth = start_sim(procs, 1, speedup=5.0)
    c = Client(ports[0])
    try:
        c.wait_prearm()
        assert c.command(400, 1) == ACCEPTED
        c.drain()
        assert c.command(22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == ACCEPTED   # MIS_TAKEOFF_ALT
        att_t, pos, sys_t = [], [], []
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            m = c.recv(["ATTITUDE", "LOCAL_POSITION_NED", "SYSTEM_TIME"], timeout=1.0)
            if m is None:
                continue
            if m.get_type() == "ATTITUDE":
                att_t.append(m.time_boot_ms)
            elif m.get_type() == "LOCAL_POSITION_NED":
                pos.append((m.time_boot_ms, m.z, m.vz))
                if -m.z > 2.0 and abs(m.vz) < 0.05:
                    break                                    # climbed to MIS_TAKEOFF_ALT (2.5 m) and stopped
            else:
                sys_t.append((m.time_boot_ms, m.time_unix_usec))
        assert pos and -pos[-1][1] > 2.0, pos[-5:]
        # one clock: each stream is monotonic and the streams interleave (latest values close together)
        for ts in (att_t, [p[0] for p in pos], [s_[0] for s_ in sys_t]):
            assert ts == sorted(ts)
        assert abs(att_t[-1] - pos[-1][0]) < 100
        # rates in sim time: ATTITUDE every 20 ms (50 Hz) of sim time, whatever the speed-up
        gaps = np.diff(att_t)
        assert float(np.median(gaps)) == pytest.approx(20.0, abs=1.0)
        # SYSTEM_TIME's unix time advances with sim time too
        assert len(sys_t) >= 2
        (b0, u0), (b1, u1) = sys_t[0], sys_t[-1]
        assert (u1 - u0) / 1e3 == pytest.approx(b1 - b0, abs=2)
        # physics on the same axis: the integral of vz over time_boot_ms is the climb
        t = np.array([p[0] for p in pos]) / 1e3
        z = np.array([p[1] for p in pos])
        vz = np.array([p[2] for p in pos])
        climb = z[-1] - z[0]
        assert climb < -1.5
        assert float(np.sum(0.5 * (vz[1:] + vz[:-1]) * np.diff(t))) == pytest.approx(climb, abs=0.1)
    finally:
        c.close()
    data = stop_and_read_truth(procs, proc, truth)
    assert data["run"]["speedup"] == 5.0 and data["run"]["sim_s"] > 0


def test_gcs_link_carries_every_vehicle_to_one_ground_station_port(procs):
    from conftest import free_udp_ports
    gcs = free_udp_ports(1)[0]
    proc, ports, truth = start_sim(procs, 2, "--gcs-port", str(gcs))
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}", source_system=255)
    try:
        seen = set()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and seen != {1, 2}:
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            if hb is not None:
                seen.add(hb.get_srcSystem())
        assert seen == {1, 2}
    finally:
        m.close()
