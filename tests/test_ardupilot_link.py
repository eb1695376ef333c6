"""The ArduPilot personality of the link, against a scripted ArduCopter-like fake served over TCP (as
ArduPilot SITL serves its SERIAL0): silent unknown parameters, C-cast integers, PARAM_SET echoes,
readiness from SYS_STATUS + EKF_STATUS_REPORT, GUIDED control from the first setpoint."""
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.onboard.mavlink_link import (ArduPilotPersonality, Autopilot, FlightMode, MavlinkLink, ParamError,
                                            Personality, personality_for)

GUIDED, BRAKE, STABILIZE = 4, 17, 0


class FakeArduCopterTcp:
    """A TCP server speaking as ArduCopter sysid 1 compid 1; frames are split across sends."""

    def __init__(self):
        self.srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(1)
        self.port = self.srv.getsockname()[1]
        self.conn = None
        self.tx = mav.MAVLink(self, srcSystem=1, srcComponent=1)
        self.rx = mav.MAVLink(None)
        self.rx.robust_parsing = True
        self.params = {"MOT_THST_HOVER": (0.39, mav.MAV_PARAM_TYPE_REAL32), "GUID_OPTIONS": (0.0, mav.MAV_PARAM_TYPE_INT32),
                       "GUID_TIMEOUT": (3.0, mav.MAV_PARAM_TYPE_REAL32)}
        self.custom_mode = STABILIZE
        self.armed = False
        self.ekf_flags = 0
        self.prearm = False
        self.received = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def write(self, buf):
        if self.conn is not None:
            half = len(buf) // 2           # a byte stream: a frame may arrive in pieces
            try:
                self.conn.sendall(buf[:half])
                time.sleep(0.001)
                self.conn.sendall(buf[half:])
            except OSError:                # the link closed first (test teardown)
                self._stop.set()

    def _run(self):
        self.srv.settimeout(0.1)
        while not self._stop.is_set() and self.conn is None:
            try:
                self.conn, _ = self.srv.accept()
            except socket.timeout:
                continue
        if self.conn is None:
            return
        self.conn.settimeout(0.05)
        next_hb = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_hb:
                base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                self.tx.send(self.tx.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                                      self.custom_mode, mav.MAV_STATE_STANDBY))
                bit = mav.MAV_SYS_STATUS_PREARM_CHECK
                self.tx.send(self.tx.sys_status_encode(bit, bit, bit if self.prearm else 0, 0, 12000, -1, -1, 0, 0, 0,
                                                       0, 0, 0))
                self.tx.send(self.tx.ekf_status_report_encode(self.ekf_flags, 0, 0, 0, 0, 0))
                self.tx.send(self.tx.local_position_ned_encode(0, 0.1, 0.0, -0.2, 0, 0, 0))
                next_hb = time.monotonic() + 0.2
            try:
                data = self.conn.recv(65535)
            except socket.timeout:
                continue
            except OSError:
                return
            for m in self.rx.parse_buffer(data) or []:
                self.received.append(m)
                t = m.get_type()
                if t == "PARAM_REQUEST_READ":
                    name = m.param_id
                    if name in self.params:        # unknown names: no answer at all (as ArduPilot)
                        v, ty = self.params[name]
                        self.tx.send(self.tx.param_value_encode(name.encode(), float(v), ty, len(self.params), 0))
                elif t == "PARAM_SET" and m.param_id in self.params:
                    self.params[m.param_id] = (m.param_value, self.params[m.param_id][1])
                    self.tx.send(self.tx.param_value_encode(m.param_id.encode(), m.param_value, m.param_type,
                                                            len(self.params), 0))
                elif t == "COMMAND_LONG":
                    if m.command == mav.MAV_CMD_DO_SET_MODE:
                        self.custom_mode = int(m.param2)
                    self.tx.send(self.tx.command_ack_encode(m.command, 0, 0, 0, m.get_srcSystem(),
                                                            m.get_srcComponent()))

    def close(self):
        self._stop.set()
        self.thread.join(1)
        for s in (self.conn, self.srv):
            if s is not None:
                s.close()


@pytest.fixture
def ap():
    fake = FakeArduCopterTcp()
    link = MavlinkLink(f"tcp:127.0.0.1:{fake.port}", source_system=200, link_loss_s=1.0,
                       personality=personality_for("ardupilot"))
    try:
        yield link, fake
    finally:
        link.close()
        fake.close()


def test_tcp_link_identifies_ardupilot_and_decodes_its_modes(ap):
    link, fake = ap
    tel = link.connect(3.0)
    assert tel.autopilot is Autopilot.ARDUPILOT and link.target_system == 1
    fake.custom_mode = BRAKE
    assert link.wait_for(lambda t: t.mode is FlightMode.HOLD, 2.0) is not None
    assert link.stats["rx_malformed"] == 0        # frames split across TCP reads parse whole


def test_unknown_parameter_names_time_out_alone_and_the_known_ones_are_read(ap):
    link, fake = ap
    link.connect(3.0)
    t0 = time.monotonic()
    with pytest.raises(ParamError) as exc:
        link.read_params(["MOT_THST_HOVER", "GUID_OPTIONS", "MPC_THR_HOVER"], timeout_s=0.3, retries=1)
    assert exc.value.missing == ["MPC_THR_HOVER"]
    assert exc.value.got == {"MOT_THST_HOVER": pytest.approx(0.39), "GUID_OPTIONS": 0.0}
    assert time.monotonic() - t0 < 2.0


def test_set_param_waits_for_the_echo_and_guid_options_thrust_bit(ap):
    link, fake = ap
    link.connect(3.0)
    pers = link.personality
    got = link.read_params(["GUID_OPTIONS"])
    change = pers.thrust_settings(got)
    assert change == {"GUID_OPTIONS": 8.0}
    assert link.set_param("GUID_OPTIONS", change["GUID_OPTIONS"]) == 8.0
    assert pers.thrust_settings(link.read_params(["GUID_OPTIONS"])) is None
    with pytest.raises(ParamError):
        link.set_param("NO_SUCH_PARAM", 1.0, timeout_s=0.2, retries=1)


def test_readiness_needs_the_prearm_bit_and_the_ekf(ap):
    link, fake = ap
    link.connect(3.0)
    pers = link.personality
    assert link.wait_for(lambda t: t.ekf_flags is not None and t.prearm_ok is not None, 2.0)
    assert not pers.ready(link.telemetry())[0]
    fake.prearm = True
    fake.ekf_flags = ArduPilotPersonality.EKF_NEEDED
    assert link.wait_for(lambda t: pers.ready(t)[0], 2.0) is not None
    fake.ekf_flags = ArduPilotPersonality.EKF_NEEDED | mav.EKF_CONST_POS_MODE
    assert link.wait_for(lambda t: not pers.ready(t)[0], 2.0) is not None


def test_guided_before_arming_takeoff_above_home_and_control_from_the_first_setpoint(ap):
    link, fake = ap
    link.connect(3.0)
    pers = link.personality
    params, mode = pers.mode_before_arm
    link.set_mode(params, mode)
    assert fake.custom_mode == GUIDED
    link.takeoff(2.5)
    tk = next(m for m in fake.received if m.get_type() == "COMMAND_LONG" and m.command == mav.MAV_CMD_NAV_TAKEOFF)
    assert tk.param7 == pytest.approx(2.5)          # metres above home, not AMSL
    fake.armed = True
    assert link.wait_for(lambda t: t.armed, 2.0)
    link.expect_control_from_setpoints()
    assert not link.in_control
    link.send_attitude_target((1.0, 0.0, 0.0, 0.0), 0.4)
    assert link.in_control
    fake.custom_mode = 6                               # RTL chosen by someone else: control taken
    assert link.wait_for(lambda t: link.offboard_lost_to_other, 2.0) is not None


def test_px4_takeoff_altitude_is_amsl_and_personalities_by_name():
    assert Personality().takeoff_param7(2.5, 488.0) == pytest.approx(490.5)
    assert ArduPilotPersonality().takeoff_param7(2.5, 488.0) == pytest.approx(2.5)
    assert isinstance(personality_for("px4"), Personality) and not isinstance(personality_for("px4"),
                                                                              ArduPilotPersonality)
    with pytest.raises(ValueError, match="unknown autopilot"):
        personality_for("betaflight")
    # PX4 integers travel bytewise, ArduPilot's as C-cast floats
    assert Personality().decode_param(Personality().encode_param(4, mav.MAV_PARAM_TYPE_INT32),
                                      mav.MAV_PARAM_TYPE_INT32) == 4.0
    assert ArduPilotPersonality().encode_param(5, mav.MAV_PARAM_TYPE_INT8) == 5.0
