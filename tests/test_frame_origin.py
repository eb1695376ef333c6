"""The frame offset between an autopilot's local frame and the shared world frame (pure)."""
import numpy as np
import pytest

from companion.onboard.frame_origin import FrameOffset, OriginError, OriginLatch, OriginSettings, latch_offset


def _samples(mean_local, n=50, dt=0.02, noise=0.02, vel=(0.0, 0.0, 0.0), seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    p = np.asarray(mean_local, float) + rng.normal(0, noise, (n, 3))
    v = np.tile(np.asarray(vel, float), (n, 1)) + rng.normal(0, 0.02, (n, 3))
    return t, p, v


def test_origin_off_the_vehicle_is_measured_and_both_directions_round_trip():
    # PX4 measured: the EKF origin 0.1 m off horizontally and 0.7 m vertically from a vehicle on the ground
    home = np.array([-2.0, 3.0, 0.0])
    t, p, v = _samples((0.1, -0.05, -0.7))
    off = latch_offset(t, p, v, home, OriginSettings(), t[-1])
    assert np.allclose(off.mean_local_ned_m, (0.1, -0.05, -0.7), atol=0.02)
    assert np.allclose(off.to_world(off.mean_local_ned_m), home)     # standing at its start
    # a hover 2.5 m above the start, in world coordinates, is asked for 2.5 m above the local reading
    tgt_w = home + [0.0, 0.0, -2.5]
    assert np.allclose(off.to_local(tgt_w), np.asarray(off.mean_local_ned_m) + [0, 0, -2.5])
    assert np.allclose(off.to_world(off.to_local(tgt_w)), tgt_w)
    assert FrameOffset.from_dict(off.as_dict()) == off


def test_the_assumption_it_replaces_would_be_wrong_by_the_origin_error():
    home = np.zeros(3)
    t, p, v = _samples((0.0, 0.0, -0.75), noise=0.0)
    latched = latch_offset(t, p, v, home, OriginSettings(), t[-1])
    naive = FrameOffset.assumed(home)
    # 2.5 m true altitude reads 3.25 m with the naive frame and 2.5 m with the latched one
    local_at_2_5 = np.array([0.0, 0.0, -0.75 - 2.5])
    assert naive.to_world(local_at_2_5)[2] == pytest.approx(-3.25)
    assert latched.to_world(local_at_2_5)[2] == pytest.approx(-2.5)


def test_not_at_the_configured_start_is_refused_horizontal_and_vertical_apart():
    # ArduPilot measured: the origin is the first GPS fix of the boot; a second flight 14.8 m away
    t, p, v = _samples((14.8, 0.0, 0.0))
    with pytest.raises(OriginError, match="not at its configured start.*14.8"):
        latch_offset(t, p, v, np.zeros(3), OriginSettings(), t[-1])
    t, p, v = _samples((0.0, 0.0, -2.0))
    with pytest.raises(OriginError, match=r"1\.9\d m vertically|2\.0\d m vertically"):
        latch_offset(t, p, v, np.zeros(3), OriginSettings(start_tol_z_m=1.5), t[-1])
    # the same vertical offset passes a looser vertical tolerance, not a looser horizontal one
    latch_offset(t, p, v, np.zeros(3), OriginSettings(start_tol_z_m=2.5), t[-1])
    with pytest.raises(OriginError):
        latch_offset(t, p, v, np.zeros(3), OriginSettings(start_tol_xy_m=5.0, start_tol_z_m=1.5), t[-1])


def test_moving_or_unsettled_vehicle_is_refused_but_a_real_hold_jitter_is_not():
    t, p, v = _samples((0, 0, 0), vel=(0.6, 0.0, 0.0))
    with pytest.raises(OriginError, match="moving"):
        latch_offset(t, p, v, np.zeros(3), OriginSettings(), t[-1])
    # 0.2 m/s of estimator velocity noise at rest is accepted with the default 0.3 m/s
    t, p, v = _samples((0, 0, 0), vel=(0.15, 0.1, 0.0))
    latch_offset(t, p, v, np.zeros(3), OriginSettings(), t[-1])
    t, p, v = _samples((0, 0, 0))
    p[-1] += [0.0, 0.9, 0.0]
    with pytest.raises(OriginError, match="wandered"):
        latch_offset(t, p, v, np.zeros(3), OriginSettings(), t[-1])


def test_too_few_samples_or_too_short_a_window_is_refused():
    t, p, v = _samples((0, 0, 0), n=5)
    with pytest.raises(OriginError, match="only 5"):
        latch_offset(t, p, v, np.zeros(3), OriginSettings(), t[-1])
    t, p, v = _samples((0, 0, 0), n=40, dt=0.005)    # 0.2 s of a 1 s window
    with pytest.raises(OriginError, match="position samples"):
        latch_offset(t, p, v, np.zeros(3), OriginSettings(), t[-1])


def test_the_latch_uses_only_the_last_window_and_counts_each_sample_once():
    latch = OriginLatch(OriginSettings(window_s=1.0), (1.0, 1.0, 0.0))
    for k in range(100):               # 2 s at 50 Hz: first second 5 m away (carried), then at rest
        tk = k * 0.02
        pos = (5.0, 0.0, 0.0) if tk < 0.9 else (0.1, 0.0, -0.3)
        latch.add(tk, pos, (0.0, 0.0, 0.0))
        latch.add(tk, pos, (0.0, 0.0, 0.0))       # the same telemetry read twice
    assert latch.n == 100
    off = latch.result(1.98)
    assert np.allclose(off.offset_ned_m, (0.9, 1.0, 0.3))
    assert off.samples in (50, 51)    # window edges inclusive


@pytest.mark.parametrize("kw", [{"window_s": 0.0}, {"rest_speed_mps": -1.0}, {"min_samples": 0},
                                {"start_tol_z_m": float("nan")}])
def test_settings_are_validated(kw):
    with pytest.raises(ValueError):
        OriginSettings(**kw)
