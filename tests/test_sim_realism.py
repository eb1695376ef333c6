"""Estimator error, EKF origin offsets and the realistic attitude response, over real loopback UDP.

The reported state must differ from the ground truth the way a real EKF's does (``--estimator-error``),
the local frame must start off zero where PX4's does (``--origin-offset``), and the realistic attitude
preset must step like PX4 SITL. Times come from the vehicle's ``time_boot_ms`` (sim time).
"""
import math
import time

import numpy as np
import pytest
from pymavlink import mavutil
from simharness import Client, px4_mode, start_sim, stop_and_read_truth, takeoff

from sim.__main__ import build_parser
from sim.estimator import ORIGIN_OFFSET_MAX_M, ORIGIN_OFFSET_MIN_M, EstimatorErrorConfig

pytestmark = pytest.mark.network
ML = mavutil.mavlink


def _roll(q) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))


def test_defaults_px4_no_estimator_error_no_origin_offset_realistic_attitude():
    args = build_parser().parse_args([])
    assert args.estimator_error is False and args.origin_offset is False and args.autopilot == "px4"
    assert args.attitude_response == "realistic"


@pytest.mark.slow
def test_reported_state_wanders_from_the_truth_by_the_configured_amount_over_a_hover(procs):
    proc, ports, truth = start_sim(procs, 1, "--estimator-error", "on", "--seed", "3", speedup=4.0)
    c = Client(ports[0])
    samples = []
    try:
        takeoff(c, alt=None)
        end = time.monotonic() + 12.0          # ~48 s of sim time at 4x
        while time.monotonic() < end:
            m = c.m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.5)
            if m is not None:
                samples.append((m.time_boot_ms / 1000.0, m.x, m.y, m.z))
    finally:
        c.close()
    data = stop_and_read_truth(procs, proc, truth)
    origin = np.array(data["vehicles_detail"][0]["origin_ned_m"])
    assert np.allclose(origin, 0.0)            # no origin offset asked for
    track = np.array(data["track"])
    s = np.array(samples)
    s = s[(s[:, 0] > s[0, 0] + 2.0) & (s[:, 0] < track[-1, 0])]
    assert len(s) > 600
    true = np.stack([np.interp(s[:, 0], track[:, 0], track[:, k]) for k in (1, 2, 3)], axis=1)
    err = s[:, 1:4] + origin - true
    rms_axis = np.sqrt(np.mean(err ** 2, axis=0))
    rms3 = float(np.sqrt(np.sum(rms_axis ** 2)))
    expected = EstimatorErrorConfig().pos_rms_3d_m         # 0.37 m with the documented defaults
    assert 0.4 * expected < rms3 < 2.0 * expected, rms_axis
    assert rms_axis[2] > max(rms_axis[0], rms_axis[1])      # mostly vertical
    assert np.abs(err).max() < 1.5
    # it wanders slowly (a bias), it is not just white noise: over 1 s of sim time it changes far less than
    # its size (white noise alone would change by sqrt(2) times its RMS)
    later = np.searchsorted(s[:, 0], s[:, 0] + 1.0)
    ok = later < len(s)
    change_1s = err[later[ok], 2] - err[ok, 2]
    assert np.sqrt(np.mean(change_1s ** 2)) < 0.5 * rms_axis[2]


def test_px4_origin_offset_is_visible_on_the_ground_per_vehicle_and_home_agrees(procs):
    proc, ports, truth = start_sim(procs, 2, "--origin-offset", "on", "--seed", "5")
    clients = [Client(p, sysid=i + 1) for i, p in enumerate(ports)]
    locals_ = []
    try:
        for c in clients:
            c.wait_prearm()
            c.drain()
            lp = c.recv("LOCAL_POSITION_NED")
            p = np.array([lp.x, lp.y, lp.z])
            assert ORIGIN_OFFSET_MIN_M - 1e-3 <= np.linalg.norm(p) <= ORIGIN_OFFSET_MAX_M + 1e-3
            assert abs(p[2]) > math.hypot(p[0], p[1])           # mostly vertical
            assert c.command(512, 242) == ML.MAV_RESULT_ACCEPTED
            home = c.recv("HOME_POSITION")
            assert np.allclose([home.x, home.y, home.z], p, atol=2e-3)   # home in the same local frame
            locals_.append(p)
    finally:
        for c in clients:
            c.close()
    assert np.linalg.norm(locals_[0] - locals_[1]) > 0.02          # independent per vehicle
    data = stop_and_read_truth(procs, proc, truth)
    starts = [np.array([0.0, 0.0, 0.0]), np.array([0.0, 3.0, 0.0])]
    for d, start, p in zip(data["vehicles_detail"], starts, locals_):
        assert np.allclose(start - np.array(d["origin_ned_m"]), p, atol=2e-3)


@pytest.mark.slow
def test_realistic_attitude_preset_steps_like_px4(procs):
    _proc, ports, _truth = start_sim(procs, 1)          # the realistic preset is the default
    c = Client(ports[0])
    try:
        takeoff(c, alt=None)
        hover = 0.5
        for _ in range(60):
            c.attitude_sp(thrust=hover)
            time.sleep(0.02)
        assert c.command(176, 1, 6) == ML.MAV_RESULT_ACCEPTED
        assert c.wait_until("HEARTBEAT", lambda h: px4_mode(h) == (6, 0), 2.0,
                            keep_streaming=lambda: c.attitude_sp(thrust=hover)) is not None
        for mid in (ML.MAVLINK_MSG_ID_ATTITUDE, ML.MAVLINK_MSG_ID_ATTITUDE_TARGET):
            assert c.command(511, mid, 4000) == ML.MAV_RESULT_ACCEPTED    # 250 Hz: sim-step resolution
        target = math.radians(5.0)
        q = (math.cos(target / 2), math.sin(target / 2), 0.0, 0.0)
        for _ in range(25):
            c.attitude_sp(thrust=hover)
            time.sleep(0.02)
        c.drain()
        att, tgt = [], []
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            c.attitude_sp(q=q, thrust=hover / math.cos(target))
            t_send = time.monotonic()
            while time.monotonic() - t_send < 0.02:
                m = c.m.recv_match(type=["ATTITUDE", "ATTITUDE_TARGET"], blocking=True, timeout=0.005)
                if m is None:
                    continue
                if m.get_type() == "ATTITUDE":
                    att.append((m.time_boot_ms / 1000.0, m.roll))
                else:
                    tgt.append((m.time_boot_ms / 1000.0, _roll(m.q)))
    finally:
        c.close()
    t0 = next(t for t, r in tgt if r > 0.5 * target)                 # the step reached the vehicle
    after = [(t - t0, r) for t, r in att if t >= t0]
    t90 = next(t for t, r in after if r >= 0.9 * target)
    peak = max(r for _, r in after)
    assert 0.33 <= t90 <= 0.5, t90                                    # PX4 SITL: 0.39-0.47 s
    assert math.radians(5.1) <= peak <= math.radians(5.7), math.degrees(peak)   # PX4: 5.2-5.5 deg
