"""Plausibility checks of received telemetry and the time_boot guard (pure)."""
import math

from hypothesis import given, strategies as st

from companion.onboard.telemetry_checks import (TelemetryLimits, TimeBootGuard, TimeGuardSettings, TimeVerdict,
                                                check_attitude, check_local_position, check_unix_time)

L = TelemetryLimits()


def test_position_and_speed_limits():
    assert check_local_position(1, 2, -3, 0.5, 0, 0, L) is None
    assert check_local_position(math.nan, 0, 0, 0, 0, 0, L) == "nonfinite"
    assert check_local_position(0, 0, 0, 0, math.inf, 0, L) == "nonfinite"
    assert check_local_position(0, 20_000, 0, 0, 0, 0, L) == "position"
    assert check_local_position(0, 0, 0, 80, 80, 0, L) == "speed"


def test_attitude_limits():
    assert check_attitude((1, 0, 0, 0), (0, 0, 0.2), L) is None
    assert check_attitude((0, 0, 0, 0), (0, 0, 0), L) == "quaternion"
    assert check_attitude((1, 0, 0, math.nan), (0, 0, 0), L) == "nonfinite"
    assert check_attitude((1, 0, 0, 0), (0, 50, 0), L) == "rates"
    assert check_unix_time(1_700_000_000, L) is None and check_unix_time(62.0, L) == "unix_time"


@given(st.floats(allow_nan=True, allow_infinity=True), st.floats(allow_nan=True, allow_infinity=True))
def test_checks_never_raise(a, b):
    r = check_local_position(a, b, 0, a, b, 0, L)
    assert r is None or isinstance(r, str)
    assert check_attitude((a, b, 0, 0), (a, 0, b), L) in (None, "nonfinite", "quaternion", "rates")


def _feed(g, start_tb, start_local, n, dt=0.02, rate=1.0, hb_every=None):
    out = []
    for i in range(n):
        hb = hb_every is not None and i % hb_every == 0
        if hb:
            g.heartbeat()
        out.append(g.check(start_tb + i * dt * rate, start_local + i * dt))
    return out


def test_normal_time_passes_and_jumps_are_rejected():
    g = TimeBootGuard()
    assert set(_feed(g, 100.0, 0.0, 50)) == {TimeVerdict.OK}
    assert g.check(100.98 + 62.0, 1.0) is TimeVerdict.JUMP_FORWARD     # the forged +62 s
    assert g.check(10.0, 1.0) is TimeVerdict.REBOOT_CANDIDATE          # one near-zero frame: not a reboot
    assert g.check(95.0, 1.0) is TimeVerdict.BACKWARDS                 # backwards, not near zero
    assert g.check(100.99, 1.01) is TimeVerdict.OK                     # the genuine stream goes on
    assert g.check(100.80, 1.02) is TimeVerdict.OK                     # small reordering tolerated
    # a long silence allows a proportionate step (at most max_rate x elapsed)
    assert g.check(100.99 + 30.0, 31.0) is TimeVerdict.OK


def test_a_reboot_is_recognised_only_with_consistent_frames_and_a_heartbeat():
    g = TimeBootGuard(TimeGuardSettings(reboot_confirm_n=5))
    _feed(g, 300.0, 0.0, 10)
    # near-zero frames without a heartbeat: never a reboot
    assert set(_feed(g, 0.5, 1.0, 20)) == {TimeVerdict.REBOOT_CANDIDATE}
    v = _feed(g, 1.0, 2.0, 10, hb_every=1)
    assert TimeVerdict.REBOOT in v and g.reboots == 1
    assert v[-1] is TimeVerdict.OK


def test_bursts_of_forged_near_zero_frames_between_genuine_ones_never_reboot():
    """Six consistent near-zero frames and a heartbeat squeezed between two genuine 50 Hz frames (what a
    fuzzer sending 150 datagrams a second from the autopilot's address produced) are not a reboot: the old
    boot's stream is still there within reboot_confirm_s."""
    g = TimeBootGuard()
    for i in range(100):
        t = i * 0.02
        assert g.check(300.0 + t, t) is TimeVerdict.OK
        for k in range(6):
            if k == 2:
                g.heartbeat()                     # a forged heartbeat inside the burst
            assert g.check(0.1 + k * 0.002, t + 0.001 + k * 0.002) is not TimeVerdict.REBOOT
    assert g.reboots == 0
    # the old stream stops and the near-zero one goes on: a reboot after reboot_confirm_s
    v = _feed(g, 0.2, 2.0, 40, hb_every=5)
    assert TimeVerdict.REBOOT in v and g.reboots == 1
    assert v.index(TimeVerdict.REBOOT) * 0.02 >= TimeGuardSettings().reboot_confirm_s - 1e-9


def test_forged_near_zero_frames_interleaved_with_the_genuine_stream_never_reboot():
    g = TimeBootGuard()
    for i in range(200):
        g.heartbeat()
        assert g.check(300.0 + i * 0.02, i * 0.02) is TimeVerdict.OK
        assert g.check(0.1, i * 0.02) is not TimeVerdict.REBOOT
    assert g.reboots == 0
