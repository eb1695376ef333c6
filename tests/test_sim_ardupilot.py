"""``python -m sim --autopilot ardupilot``: the simulator as an ArduCopter vehicle, over real loopback UDP.

Each test drives a real simulator process with pymavlink and checks what a companion written for a real
ArduCopter relies on (docs/SIMULATOR.md, "ArduCopter"). Times are read from the vehicle's own
``time_boot_ms`` (sim time), never from the wall clock.
"""
import math
import os
import socket
import subprocess
import sys
import time

import pytest
from conftest import ROOT
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav2
from simharness import Client, armed, start_sim, stop_and_read_truth

pytestmark = pytest.mark.network
ML = mavutil.mavlink
ACCEPTED, FAILED = ML.MAV_RESULT_ACCEPTED, ML.MAV_RESULT_FAILED
STABILIZE, GUIDED, LOITER, RTL, LAND, BRAKE, GUIDED_NOGPS = 0, 4, 5, 6, 9, 17, 20
CLIENT_SYSID = 245   # simharness.Client's source system


def ardu(procs, *extra, speedup=1.0, ready="1.0"):
    proc, ports, truth = start_sim(procs, 1, "--autopilot", "ardupilot", "--ready-delay", ready, *extra,
                                   speedup=speedup)
    return proc, Client(ports[0]), truth


def sim_time_s(c: Client) -> float:
    c.drain()
    return c.recv("ATTITUDE").time_boot_ms / 1000.0


def set_mode(c: Client, mode: int) -> int:
    """DO_SET_MODE with base_mode 1 (custom) and the ArduCopter mode number; returns the (single) ack."""
    c.drain()
    c.m.mav.command_long_send(1, 1, ML.MAV_CMD_DO_SET_MODE, 0, 1, mode, 0, 0, 0, 0, 0)
    ack = c.recv("COMMAND_ACK", cond=lambda a: a.command == ML.MAV_CMD_DO_SET_MODE)
    assert ack is not None
    return ack.result


def param(c: Client, name: str, timeout=1.5):
    c.m.mav.param_request_read_send(1, 1, name.encode(), -1)
    return c.recv("PARAM_VALUE", timeout, cond=lambda p: p.param_id == name)


def set_param(c: Client, name: str, value: float, ptype=ML.MAV_PARAM_TYPE_REAL32):
    c.m.mav.param_set_send(1, 1, name.encode(), float(value), ptype)   # C cast: the float is the value
    echo = c.recv("PARAM_VALUE", cond=lambda p: p.param_id == name)
    assert echo is not None and echo.param_value == pytest.approx(value, abs=1e-4), name


def wait_ready(c: Client, timeout=10.0):
    c.wait_prearm(timeout)


def guided_takeoff(c: Client, alt_m: float = 3.0):
    wait_ready(c)
    assert set_mode(c, GUIDED) == ACCEPTED
    assert c.command(400, 1) == ACCEPTED
    assert c.command(22, 0, 0, 0, 0, 0, 0, alt_m) == ACCEPTED
    lp = c.wait_until("LOCAL_POSITION_NED", lambda m: abs(-m.z - alt_m) < 0.15 and abs(m.vz) < 0.1, 20.0)
    assert lp is not None, "take-off did not reach its altitude"
    c.drain()


def test_heartbeat_mode_numbers_and_one_ack(procs):
    _proc, c, _truth = ardu(procs)
    try:
        hb = c.heartbeat()
        assert hb.autopilot == ML.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == ML.MAV_TYPE_QUADROTOR
        assert hb.custom_mode == STABILIZE and hb.base_mode & ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not armed(hb)
        for mode in (GUIDED, LOITER, BRAKE, GUIDED_NOGPS, RTL, LAND, STABILIZE):
            assert set_mode(c, mode) == ACCEPTED          # disarmed: any mode is accepted
            assert c.recv("COMMAND_ACK", 0.5, cond=lambda a: a.command == 176) is None   # one ack only
            assert c.wait_until("HEARTBEAT", lambda h, m=mode: h.custom_mode == m, 3.0) is not None
        assert set_mode(c, 99) == FAILED                  # not an ArduCopter mode
        assert c.command(512, 148) == ACCEPTED
        av = c.recv("AUTOPILOT_VERSION")
        assert av.capabilities & ML.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        assert not av.capabilities & ML.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    finally:
        c.close()


def test_parameters_c_cast_types_and_silence_for_unknown_names(procs):
    proc, c, truth = ardu(procs)
    try:
        c.m.mav.param_request_list_send(1, 1)
        seen = {}
        while (pv := c.recv("PARAM_VALUE", timeout=1.5)) is not None:
            seen[pv.param_id] = pv
        assert {"MOT_THST_HOVER", "GUID_TIMEOUT", "GUID_OPTIONS", "FS_GCS_ENABLE", "FS_GCS_TIMEOUT",
                "MAV_GCS_SYSID", "MAV_SYSID", "RTL_ALT", "WPNAV_SPEED"} <= set(seen)
        assert len(seen) == next(iter(seen.values())).param_count
        # integers are C-cast floats with ArduPilot's own types
        assert seen["MAV_SYSID"].param_value == 1.0 and seen["MAV_SYSID"].param_type == ML.MAV_PARAM_TYPE_INT16
        assert seen["MAV_GCS_SYSID"].param_value == 255.0
        assert seen["FS_GCS_ENABLE"].param_type == ML.MAV_PARAM_TYPE_INT8
        assert seen["GUID_OPTIONS"].param_type == ML.MAV_PARAM_TYPE_INT32
        assert seen["RTL_ALT"].param_value == 1500.0
        assert seen["GUID_TIMEOUT"].param_value == pytest.approx(3.0)
        assert seen["MOT_THST_HOVER"].param_value == pytest.approx(0.39)
        set_param(c, "GUID_OPTIONS", 8, ML.MAV_PARAM_TYPE_INT32)
        # an unknown name: no PARAM_VALUE and no PARAM_ERROR, by read or by set
        c.drain()
        c.m.mav.param_request_read_send(1, 1, b"MPC_THR_HOVER", -1)
        c.m.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, ML.MAV_PARAM_TYPE_REAL32)
        assert c.recv(["PARAM_VALUE", "PARAM_ERROR"], timeout=1.5) is None
    finally:
        c.close()
    stats = stop_and_read_truth(procs, proc, truth)["vehicles_detail"][0]["stats"]
    assert stats["unknown_param_unanswered"] == 2


def test_readiness_origin_home_then_position_estimate(procs):
    _proc, c, _truth = ardu(procs, "--home-delay", "1.5", ready="4.0")
    try:
        # EKF_STATUS_REPORT only when asked for
        assert c.recv("EKF_STATUS_REPORT", timeout=1.0) is None
        assert c.command(511, 193, 200000) == ACCEPTED
        ekf = c.recv("EKF_STATUS_REPORT")
        assert ekf.flags & 128 and not ekf.flags & 8               # constant-position mode, no horizontal
        assert c.command(400, 1) == FAILED                          # not armable yet
        st = c.recv("STATUSTEXT", cond=lambda s: "PreArm" in s.text)
        assert st is not None
        home = c.wait_until("HOME_POSITION", lambda m: True, 5.0)
        assert home is not None and home.time_usec >= 1.5e6
        assert (home.x, home.y, home.z) == (0.0, 0.0, 0.0)        # home is the EKF origin at first fix
        lp = c.wait_until("LOCAL_POSITION_NED", lambda m: True, 6.0)
        assert lp is not None and lp.time_boot_ms >= 4000            # only once the EKF uses GPS
        assert abs(lp.x) + abs(lp.y) + abs(lp.z) < 1e-3            # local origin: the vehicle's first fix
        assert c.recv("SYS_STATUS").onboard_control_sensors_health & ML.MAV_SYS_STATUS_PREARM_CHECK
        ekf = c.recv("EKF_STATUS_REPORT", cond=lambda e: e.flags & 8)
        assert ekf is not None and not ekf.flags & 128
        assert set_mode(c, GUIDED) == ACCEPTED
        assert c.command(400, 1) == ACCEPTED
    finally:
        c.close()


def test_guided_rules_relative_takeoff_and_setpoints_only_in_guided(procs):
    proc, c, truth = ardu(procs, speedup=2.0)
    try:
        wait_ready(c)
        assert c.command(400, 1) == ACCEPTED                       # STABILIZE is armable ...
        assert c.command(22, 0, 0, 0, 0, 0, 0, 3.0) == FAILED      # ... but has no take-off
        assert c.command(400, 0) == ACCEPTED
        assert set_mode(c, GUIDED) == ACCEPTED
        assert c.command(22, 0, 0, 0, 0, 0, 0, 3.0) == FAILED      # disarmed
        assert c.command(400, 1) == ACCEPTED
        assert c.command(22, 0, 0, 0, 0, 0, 0, 3.0) == ACCEPTED    # 3 m above home, not AMSL
        lp = c.wait_until("LOCAL_POSITION_NED", lambda m: abs(m.z + 3.0) < 0.15 and abs(m.vz) < 0.1, 20.0)
        assert lp is not None
        gp = c.recv("GLOBAL_POSITION_INT")
        assert gp.relative_alt == pytest.approx(3000, abs=200)
        assert c.heartbeat().custom_mode == GUIDED                 # stays in GUIDED after take-off
        assert c.command(22, 0, 0, 0, 0, 0, 0, 6.0) == FAILED      # already flying
        # LOITER: a tilted attitude setpoint is ignored
        assert set_mode(c, LOITER) == ACCEPTED
        tilt = (math.cos(math.radians(10) / 2), math.sin(math.radians(10) / 2), 0.0, 0.0)
        for _ in range(40):
            c.attitude_sp(q=tilt, thrust=0.5)
            time.sleep(0.01)
        c.drain()
        assert abs(math.degrees(c.recv("ATTITUDE").roll)) < 1.0
        # GUIDED: obeyed at once, no stream needed before the switch
        assert set_mode(c, GUIDED) == ACCEPTED
        att = c.wait_until("ATTITUDE", lambda a: math.degrees(a.roll) > 9.0, 3.0,
                           keep_streaming=lambda: c.attitude_sp(q=tilt, thrust=0.5))
        assert att is not None
    finally:
        c.close()
    stats = stop_and_read_truth(procs, proc, truth)["vehicles_detail"][0]["stats"]
    assert stats["ignored_setpoint_wrong_mode"] >= 30
    assert stats["cmd_22_failed"] == 3


def _stream(c: Client, seconds: float, q=(1.0, 0.0, 0.0, 0.0), thrust=0.5, rate_hz=50.0):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        c.attitude_sp(q=q, thrust=thrust)
        time.sleep(1.0 / rate_hz)


def _state(c: Client):
    c.drain()
    lp = c.recv("LOCAL_POSITION_NED")
    return lp.time_boot_ms / 1000.0, -lp.z, -lp.vz


def test_thrust_is_climb_rate_unless_guid_options_8_then_thrust_with_angle_boost(procs):
    _proc, c, _truth = ardu(procs)
    try:
        guided_takeoff(c, 4.0)
        _stream(c, 1.5, thrust=0.5)                     # climb-rate semantics: 0.5 holds altitude
        _, alt0, _ = _state(c)
        _stream(c, 2.0, thrust=0.5)
        _, alt1, vup = _state(c)
        assert abs(alt1 - alt0) < 0.2 and abs(vup) < 0.15
        _stream(c, 2.5, thrust=0.8)                     # 0.8: climb at 0.3 * 2 * WPNAV_SPEED_UP = 1.5 m/s
        _, _, vup = _state(c)
        assert vup == pytest.approx(1.5, abs=0.2)
        _stream(c, 2.5, thrust=0.2)                     # 0.2: descend at 0.3 * 2 * WPNAV_SPEED_DN = 0.9 m/s
        _, _, vup = _state(c)
        assert vup == pytest.approx(-0.9, abs=0.15)
        _stream(c, 2.0, thrust=0.5)
        set_param(c, "GUID_OPTIONS", 8, ML.MAV_PARAM_TYPE_INT32)
        # thrust semantics: the true hover thrust (0.37 here), tilted 25 degrees, NOT divided by cos(tilt):
        # the autopilot's angle boost keeps the altitude (without it: -0.9 m/s^2)
        roll = math.radians(25.0)
        q = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
        _stream(c, 0.5, q=q, thrust=0.37)
        _t0, alt0, _ = _state(c)
        _stream(c, 1.5, q=q, thrust=0.37)
        _t1, alt1, vup = _state(c)
        assert abs(vup) < 0.3 and abs(alt1 - alt0) < 0.4
        _stream(c, 1.0, thrust=0.5)                     # 0.5 is now a real thrust above hover: it climbs
        _, _, vup = _state(c)
        assert vup > 1.5
    finally:
        c.close()


def test_guid_timeout_levels_and_holds_altitude_but_keeps_drifting(procs):
    _proc, c, _truth = ardu(procs)
    try:
        guided_takeoff(c, 4.0)
        set_param(c, "GUID_TIMEOUT", 1.5)
        roll = math.radians(10.0)
        q = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
        _stream(c, 1.5, q=q, thrust=0.5)
        c.drain()
        t_last = c.recv("ATTITUDE").time_boot_ms / 1000.0      # the last setpoint went out just before
        # still tilted inside GUID_TIMEOUT
        att = c.wait_until("ATTITUDE", lambda a: a.time_boot_ms / 1000.0 > t_last + 1.2, 3.0)
        assert math.degrees(att.roll) > 8.0
        # levelled after it, within the attitude response
        lvl = c.wait_until("ATTITUDE", lambda a: abs(math.degrees(a.roll)) < 1.0, 4.0)
        assert lvl is not None
        assert t_last + 1.5 < lvl.time_boot_ms / 1000.0 < t_last + 1.5 + 1.0
        c.drain()
        _, alt0, _ = _state(c)
        time.sleep(2.0)
        lp = c.recv("LOCAL_POSITION_NED")
        c.drain()
        lp = c.recv("LOCAL_POSITION_NED")
        assert abs(-lp.z - alt0) < 0.3                         # holds altitude
        assert math.hypot(lp.vx, lp.vy) > 0.5                  # but no position hold: still drifting
        assert c.heartbeat().custom_mode == GUIDED
    finally:
        c.close()


def test_gcs_failsafe_lands_and_disarms_and_home_moves_at_the_next_arming(procs):
    _proc, c, _truth = ardu(procs, speedup=2.0)
    try:
        set_param(c, "FS_GCS_ENABLE", 5, ML.MAV_PARAM_TYPE_INT8)
        set_param(c, "FS_GCS_TIMEOUT", 2.0)
        set_param(c, "MAV_GCS_SYSID", CLIENT_SYSID, ML.MAV_PARAM_TYPE_INT16)
        last_hb = [0.0]

        def heartbeat():
            if time.monotonic() - last_hb[0] > 0.25:
                c.m.mav.heartbeat_send(ML.MAV_TYPE_GCS, ML.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                last_hb[0] = time.monotonic()
        heartbeat()
        wait_ready(c)
        assert set_mode(c, GUIDED) == ACCEPTED
        assert c.command(400, 1) == ACCEPTED
        assert c.command(22, 0, 0, 0, 0, 0, 0, 3.0) == ACCEPTED

        def fly_east():
            heartbeat()
            c.m.mav.set_position_target_local_ned_send(0, 1, 1, ML.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                       0.0, 4.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0)
        assert c.wait_until("LOCAL_POSITION_NED", lambda m: m.z < -2.9, 20.0, keep_streaming=heartbeat)
        lp = c.wait_until("LOCAL_POSITION_NED", lambda m: abs(m.y - 4.0) < 0.1 and math.hypot(m.vx, m.vy) < 0.1,
                          20.0, keep_streaming=fly_east)
        assert lp is not None
        # a last heartbeat, then none; heartbeats from another system (77) do not count
        c.m.mav.heartbeat_send(ML.MAV_TYPE_GCS, ML.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        c.drain()
        t_last = c.recv("ATTITUDE").time_boot_ms / 1000.0
        enc = mav2.MAVLink(None, srcSystem=77, srcComponent=190)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        frame = enc.heartbeat_encode(ML.MAV_TYPE_GCS, ML.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(enc)
        try:
            hb = c.wait_until("HEARTBEAT", lambda h: h.custom_mode == LAND, 6.0,
                              keep_streaming=lambda: sock.sendto(frame, next(iter(c.m.clients))))
        finally:
            sock.close()
        assert hb is not None
        t_land = c.recv("ATTITUDE").time_boot_ms / 1000.0
        assert 1.9 <= t_land - t_last <= 2.5                  # FS_GCS_TIMEOUT after the last heartbeat
        hb = c.wait_until("HEARTBEAT", lambda h: not armed(h), 20.0)
        assert hb is not None and hb.custom_mode == LAND       # landed and disarmed by the land detector
        assert c.recv("EXTENDED_SYS_STATE").landed_state == ML.MAV_LANDED_STATE_ON_GROUND
        # the local origin stays at the first fix; home moves to where the vehicle is armed again
        heartbeat()
        assert set_mode(c, GUIDED) == ACCEPTED
        assert c.command(400, 1) == ACCEPTED
        home = c.recv("HOME_POSITION", timeout=5.0)
        lp = c.recv("LOCAL_POSITION_NED")
        assert home.y == pytest.approx(4.0, abs=0.15) and lp.y == pytest.approx(4.0, abs=0.15)
    finally:
        c.close()


@pytest.mark.parametrize("args, needle", [
    (["--autopilot", "ardupilot", "--home-delay", "5", "--ready-delay", "2"], "--ready-delay"),
    (["--ready-delay", "-1"], "--ready-delay"),
    (["--autopilot", "inav"], "--autopilot"),
    (["--estimator-error", "yes"], "--estimator-error"),
    (["--attitude-response", "snappy"], "--attitude-response"),
])
def test_bad_personality_and_realism_arguments_exit_2_naming_the_flag(args, needle):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "sim", *args, "--duration", "0.1"], capture_output=True, text=True,
                       timeout=60, cwd=ROOT, env=env, check=False)
    assert r.returncode == 2 and needle in r.stderr, r.stderr
