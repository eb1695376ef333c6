"""The emulated ArduCopter flight stack without sockets: land detector, auto-disarm, RTL, hover learning,
GCS-failsafe actions, estimator error model. Stepped in sim time with the real plant and inner loop."""
import math

import numpy as np
import pytest

from sim.arducopter import LAND_DETECT_S, ArduCopterStack, CopterMode
from sim.autopilot import ATTITUDE_PRESETS
from sim.estimator import EstimatorError, EstimatorErrorConfig, origin_offset_ned_m
from sim.flightstack import Verdict
from sim.physics import G_MPS2, QuadParams
from stackloop import StackLoop

P = QuadParams(max_thrust_n=QuadParams().mass_kg * G_MPS2 / 0.37)   # the ArduPilot personality's airframe
DT = 0.004


class Loop(StackLoop):
    def __init__(self, start=(0.0, 0.0, 0.0)):
        super().__init__(ArduCopterStack(1, np.array(start, float), 0.39, home_delay_s=0.2, ready_delay_s=0.4), P,
                         ATTITUDE_PRESETS["realistic"], start, DT)


def airborne(loop: Loop, alt=3.0):
    loop.run_for(0.5)
    fs = loop.fs
    assert fs.request_mode(CopterMode.GUIDED, loop.pos, 0.0, loop.t) == Verdict.ACCEPTED
    assert fs.request_arm(True, False, loop.t) == Verdict.ACCEPTED
    assert fs.request_takeoff(alt, loop.pos, 0.0, loop.t) == Verdict.ACCEPTED
    assert loop.run_until(lambda: fs.guided == "hold", 10.0)
    assert -loop.pos[2] == pytest.approx(alt, abs=0.15)


def test_armed_without_take_off_disarms_after_disarm_delay():
    loop = Loop()
    loop.run_for(0.5)
    fs = loop.fs
    fs.request_mode(CopterMode.GUIDED, loop.pos, 0.0, loop.t)
    t_arm = loop.t
    assert fs.request_arm(True, False, loop.t) == Verdict.ACCEPTED
    assert loop.run_until(lambda: not fs.armed, 12.0)
    assert loop.t - t_arm == pytest.approx(fs.param("DISARM_DELAY"), abs=0.05)
    assert -loop.pos[2] < 1e-6     # never left the ground


def test_rtl_climbs_to_rtl_alt_returns_lands_and_disarms_at_once():
    loop = Loop()
    airborne(loop)
    fs = loop.fs
    fs.set_param("RTL_ALT", 500)                     # cm
    fs.pos_sp = None
    fs.hold_target = np.array([6.0, 0.0, -3.0])      # fly away first
    loop.run_for(8.0)
    assert loop.pos[0] > 5.5
    assert fs.request_mode(CopterMode.RTL, loop.pos, 0.0, loop.t) == Verdict.ACCEPTED
    peak = [0.0]

    def done():
        peak[0] = max(peak[0], -loop.pos[2])
        return not fs.armed
    assert loop.run_until(done, 60.0)
    assert peak[0] == pytest.approx(5.0, abs=0.3)
    assert np.hypot(*loop.pos[:2]) < fs.param("WPNAV_RADIUS") / 100 + 0.1
    assert fs.landed and loop.plant.max_touchdown_speed_mps[0] < 0.8


def test_hover_throttle_is_learnt_towards_the_true_one():
    loop = Loop()
    airborne(loop)
    assert loop.fs.param("MOT_THST_HOVER") > 0.375
    loop.run_for(40.0)
    assert loop.fs.param("MOT_THST_HOVER") == pytest.approx(0.37, abs=0.004)


@pytest.mark.parametrize("action, mode", [(1, CopterMode.RTL), (5, CopterMode.LAND), (7, CopterMode.BRAKE)])
def test_gcs_failsafe_actions(action, mode):
    loop = Loop()
    fs = loop.fs
    fs.set_param("FS_GCS_ENABLE", action)
    fs.on_heartbeat(255, 0.0)
    airborne(loop)
    fs.on_heartbeat(254, loop.t)        # not the GCS: ignored
    t_hb = fs.gcs_last_s
    assert loop.run_until(lambda: fs.mode != CopterMode.GUIDED, 10.0)
    assert fs.mode == mode and fs.failsafe
    assert loop.t - t_hb == pytest.approx(fs.param("FS_GCS_TIMEOUT"), abs=2 * DT)


@pytest.mark.parametrize("fs_options, mode_after", [(16.0, CopterMode.BRAKE), (0.0, CopterMode.LAND)])
def test_gcs_failsafe_in_brake_continues_with_the_default_fs_options(fs_options, mode_after):
    """ArduCopter's default FS_OPTIONS (bit 4) leaves a vehicle in BRAKE (pilot-controlled) hovering when the
    companion's heartbeats stop; with the bit clear the failsafe lands it."""
    loop = Loop()
    fs = loop.fs
    assert fs.param("FS_OPTIONS") == 16.0                 # ArduCopter's default
    fs.set_param("FS_GCS_ENABLE", 5)
    fs.set_param("FS_OPTIONS", fs_options)
    fs.on_heartbeat(255, 0.0)
    airborne(loop)
    fs.request_mode(CopterMode.BRAKE, loop.pos, 0.0, loop.t)
    fs.on_heartbeat(255, loop.t)
    loop.run_for(fs.param("FS_GCS_TIMEOUT") + 1.0)
    assert fs.mode == mode_after
    assert ("GCS Failsafe - Continuing Pilot Control" in fs.events) == (fs_options == 16.0)


def test_land_detector_needs_its_trigger_time_then_land_disarms():
    loop = Loop()
    airborne(loop, alt=1.0)
    fs = loop.fs
    fs.request_mode(CopterMode.LAND, loop.pos, 0.0, loop.t)
    assert loop.run_until(lambda: bool(loop.plant.on_ground[0]), 10.0)
    t_touch = loop.t
    assert loop.run_until(lambda: not fs.armed, 3.0)
    assert loop.t - t_touch == pytest.approx(LAND_DETECT_S, abs=0.05)


def test_estimator_error_model_statistics_and_independence():
    cfg = EstimatorErrorConfig()
    a, b = EstimatorError(cfg, (1, 0)), EstimatorError(cfg, (1, 1))
    ea = np.array([a.step(0.02)[0] for _ in range(100_000)])   # 2000 s
    eb = np.array([b.step(0.02)[0] for _ in range(100_000)])
    rms = np.sqrt(np.mean(ea ** 2, axis=0))
    assert rms[0] == pytest.approx(math.hypot(cfg.pos_bias_std_h_m, cfg.pos_noise_std_h_m), rel=0.3)
    assert rms[2] == pytest.approx(math.hypot(cfg.pos_bias_std_v_m, cfg.pos_noise_std_v_m), rel=0.3)
    assert abs(np.corrcoef(ea[:, 2], eb[:, 2])[0, 1]) < 0.2               # vehicles independent
    again = EstimatorError(cfg, (1, 0))
    assert np.allclose(again.step(0.02)[0], ea[0])                         # seeded: reproducible
    offs = np.array([origin_offset_ned_m((0, 2, i)) for i in range(200)])
    n = np.linalg.norm(offs, axis=1)
    assert n.min() >= 0.07 - 1e-9 and n.max() <= 0.75 + 1e-9
    assert np.mean(np.abs(offs[:, 2]) > np.hypot(offs[:, 0], offs[:, 1])) > 0.8   # mostly vertical


def test_guided_velocity_setpoint_times_out_to_a_stop_and_position_setpoints_only_in_guided():
    from sim.flightstack import PositionSetpoint
    loop = Loop()
    airborne(loop)
    fs = loop.fs
    sp = PositionSetpoint(loop.t, np.full(3, np.nan), np.array([1.0, 0.0, 0.0]), math.nan)
    assert fs.on_position_setpoint(sp)
    t_sp = loop.t
    loop.run_for(2.0)
    assert loop.plant.X[0, 3] == pytest.approx(1.0, abs=0.15)          # flying north at 1 m/s
    assert loop.run_until(lambda: fs.guided == "hold", 3.0)
    assert loop.t - t_sp == pytest.approx(fs.param("GUID_TIMEOUT"), abs=0.05)
    loop.run_for(4.0)
    assert abs(loop.plant.X[0, 3]) < 0.05                               # stopped and holding
    fs.request_mode(CopterMode.LOITER, loop.pos, 0.0, loop.t)
    assert not fs.on_position_setpoint(sp)                              # ignored outside GUIDED
