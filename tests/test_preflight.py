"""The pre-flight audit of the autopilot's own failsafe (pure)."""
import math

import pytest

from companion.onboard.config import OffboardLossAction as A
from companion.onboard.preflight import AuditLimits, audit, fixes, read_failsafe, required_return_alt_m

PX4_DEFAULT = {"COM_OBL_RC_ACT": 0.0, "COM_OF_LOSS_T": 1.0, "RTL_RETURN_ALT": 5.0}
ARDU_DEFAULT = {"FS_GCS_ENABLE": 0.0, "FS_GCS_TIMEOUT": 5.0, "MAV_GCS_SYSID": 255.0, "GUID_TIMEOUT": 3.0,
                "RTL_ALT": 1500.0, "FS_OPTIONS": 16.0}


def test_px4_default_means_return_and_the_log_line_says_so():
    r = read_failsafe("px4", PX4_DEFAULT)
    assert r.action is A.RETURN and r.return_alt_m == 5.0
    line = r.describe()
    assert "return at 5.0 m above home" in line and "COM_OBL_RC_ACT = 0" in line and "hold/land" not in line
    problems = audit(r, AuditLimits(), 7.0, 1)
    assert [p.param for p in problems] == ["COM_OBL_RC_ACT"]
    msg = problems[0].message
    assert "COM_OBL_RC_ACT = 0" in msg and "return" in msg and "fix: set COM_OBL_RC_ACT = 4 (land) or 5 (hold)" in msg


@pytest.mark.parametrize("value, action", [(4, A.LAND), (5, A.HOLD)])
def test_px4_land_or_hold_pass(value, action):
    r = read_failsafe("px4", {**PX4_DEFAULT, "COM_OBL_RC_ACT": float(value)})
    assert r.action is action and audit(r, AuditLimits(), 7.0, 1) == []
    assert "return" not in r.describe()


def test_return_only_when_its_altitude_clears_obstacles_and_the_formation():
    lim = AuditLimits(allowed=(A.RETURN, A.LAND))
    # leader_avoidance-like: a 6 m column, formation at 2.5-3.5 m, home on the ground
    need = required_return_alt_m([6.0], 3.5, 0.0, 1.0)
    assert need == pytest.approx(7.0)
    low = audit(read_failsafe("px4", PX4_DEFAULT), lim, need, 1)
    assert [p.param for p in low] == ["RTL_RETURN_ALT"] and "5.0 m above home" in low[0].message
    assert audit(read_failsafe("px4", {**PX4_DEFAULT, "RTL_RETURN_ALT": 8.0}), lim, need, 1) == []
    fx = fixes(read_failsafe("px4", PX4_DEFAULT), lim, need, 1)
    assert fx == {"RTL_RETURN_ALT": 7.0}


def test_setpoint_timeout_bounded_and_terminate_refused():
    r = read_failsafe("px4", {**PX4_DEFAULT, "COM_OBL_RC_ACT": 6.0, "COM_OF_LOSS_T": 10.0})
    ps = {p.param: p for p in audit(r, AuditLimits(), 7.0, 1)}
    assert set(ps) == {"COM_OBL_RC_ACT", "COM_OF_LOSS_T"} and "other" in ps["COM_OBL_RC_ACT"].message
    assert fixes(r, AuditLimits(), 7.0, 1) == {"COM_OBL_RC_ACT": 4.0, "COM_OF_LOSS_T": 1.0}


def test_ardupilot_defaults_refused_for_every_reason_and_fixes_make_it_pass():
    r = read_failsafe("ardupilot", ARDU_DEFAULT)
    assert r.action is A.NONE and r.return_alt_m == 15.0
    ps = {p.param: p.message for p in audit(r, AuditLimits(), 7.0, 3)}
    assert set(ps) == {"FS_GCS_ENABLE", "MAV_GCS_SYSID", "FS_OPTIONS"}
    assert "fix: set FS_GCS_ENABLE = 5 (land) or 7 (hold)" in ps["FS_GCS_ENABLE"]
    assert "MAV_GCS_SYSID = 255" in ps["MAV_GCS_SYSID"] and "set MAV_GCS_SYSID = 3" in ps["MAV_GCS_SYSID"]
    assert "FS_OPTIONS = 16" in ps["FS_OPTIONS"] and "BRAKE" in ps["FS_OPTIONS"] and "set FS_OPTIONS = 0" in ps["FS_OPTIONS"]
    fx = fixes(r, AuditLimits(), 7.0, 3)
    assert fx == {"FS_GCS_ENABLE": 5.0, "MAV_GCS_SYSID": 3.0, "FS_OPTIONS": 0.0}
    fixed = read_failsafe("ardupilot", {**ARDU_DEFAULT, **fx})
    assert fixed.action is A.LAND and audit(fixed, AuditLimits(), 7.0, 3) == []
    assert "FS_GCS_TIMEOUT 5 s (MAV_GCS_SYSID 3)" in fixed.describe()


@pytest.mark.parametrize("value, refused, fixed_to", [(0, False, None), (8, False, None), (16, True, 0.0),
                                                     (24, True, 8.0), (2 + 16 + 32, True, 34.0)])
def test_ardupilot_fs_options_bit_4_is_refused_and_only_that_bit_is_cleared(value, refused, fixed_to):
    good = {**ARDU_DEFAULT, "FS_GCS_ENABLE": 5.0, "MAV_GCS_SYSID": 3.0, "FS_OPTIONS": float(value)}
    r = read_failsafe("ardupilot", good)
    assert r.fs_options == value
    assert [p.param for p in audit(r, AuditLimits(), 7.0, 3)] == (["FS_OPTIONS"] if refused else [])
    assert fixes(r, AuditLimits(), 7.0, 3).get("FS_OPTIONS") == fixed_to


def test_unreadable_parameters_are_refused_by_name():
    r = read_failsafe("ardupilot", {"FS_GCS_ENABLE": 5.0, "GUID_TIMEOUT": 3.0})
    ps = [p.param for p in audit(r, AuditLimits(), 7.0, 1)]
    assert "MAV_GCS_SYSID" in ps and "FS_GCS_TIMEOUT" in ps and "RTL_ALT" not in ps   # not returning
    assert "FS_OPTIONS" in ps
    assert math.isnan(read_failsafe("px4", {}).action_value)
    assert "could not be read" in audit(read_failsafe("px4", {}), AuditLimits(), 7.0, 1)[0].message
