"""One simulated vehicle on the wire: a PX4- or ArduCopter-style MAVLink 2 endpoint (docs/SIMULATOR.md).

Every vehicle owns its UDP sockets (API link, optional GCS link), sends from the socket it receives on,
and answers the sender's address, like PX4 SITL. Decoding and validation happen here; the behaviour
lives in the flight stack (:class:`sim.flightstack.FlightStack` or :class:`sim.arducopter.ArduCopterStack`)
and every wire-level difference between the autopilots in the :class:`sim.personality.Personality`. Anything malformed, non-finite, out of range, addressed
to another system, or beyond the per-tick flood cap is dropped and counted (``stats``), logged, and
summarised in a STATUSTEXT at most every few seconds; nothing from the wire reaches the physics
unchecked.
"""
from __future__ import annotations

import errno
import logging
import math
import socket
import struct
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mav

import mavsign

from .flightstack import AttitudeSetpoint, PositionSetpoint, Verdict
from .personality import PX4_CAPABILITIES, Personality, Px4Personality

log = logging.getLogger(__name__)

MAX_DATAGRAMS_PER_TICK = 200      # flood cap per link and control tick; the rest is drained and counted
STATUS_REPORT_PERIOD_S = 5.0
PARTNER_TIMEOUT_S = 5.0
#: setpoints: one the network reordered behind a newer one is dropped (the newer one is already applied)
_SETPOINT_MSGS = frozenset({"SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED"})
MODE_VERDICT_DELAY_S = 0.02       # PX4's commander answers DO_SET_MODE a little after the receiver           # a link's telemetry moves to a new sender after this much silence

#: default telemetry rates [Hz] (docs/MAVLINK.md A.4); SET_MESSAGE_INTERVAL changes them per link
DEFAULT_RATES_HZ = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    mav.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 30.0,
    mav.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    mav.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    mav.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mav.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    mav.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}
#: messages that may be requested or given an interval but are not streamed by default
ON_REQUEST = {mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, mav.MAVLINK_MSG_ID_HOME_POSITION,
              mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN}

EKF_STATUS_REPORT = 193          # ardupilotmega dialect; ArduPilot personality only

SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
           | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_AHRS
           | mav.MAV_SYS_STATUS_SENSOR_BATTERY)

CAPABILITIES = PX4_CAPABILITIES

FORCE_MAGIC = 21196
FTP_OPCODE_NAK = 129
FTP_ERR_UNKNOWN_COMMAND = 7


def encode_param_value(value: float, kind: str) -> float:
    """PX4 bytewise encoding (see :meth:`sim.personality.Px4Personality.encode_param`)."""
    return Px4Personality().encode_param(value, kind)


def decode_param_value(raw: float, param_type: int, kind: str) -> float:
    return Px4Personality().decode_param(raw, param_type, kind)


def _finite(*xs) -> bool:
    return all(math.isfinite(x) for x in xs)


class Link:
    """One UDP endpoint of a vehicle: socket, MAVLink codec, telemetry schedule."""

    def __init__(self, name: str, sysid: int, bind: tuple[str, int], remote: tuple[str, int], dialect=mav,
                 not_streamed=frozenset()):
        self.name = name
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.remote = remote
        self.remote_heard_s = -math.inf   # sim time the current partner was last heard from
        self.reply_to = None              # while handling a message: its sender (replies go there)
        self.refused = False              # the remote answered "port unreachable"
        self.tx = dialect.MAVLink(self, srcSystem=sysid, srcComponent=1)
        self.rx = dialect.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.rx.robust_parsing = True
        self.intervals_s = {mid: 1.0 / hz for mid, hz in DEFAULT_RATES_HZ.items() if mid not in not_streamed}
        self.next_due = {mid: 0.0 for mid in self.intervals_s}
        self.next_any_due = 0.0   # earliest next_due: lets most ticks skip the schedule
        self.sent = 0
        self.send_errors = 0
        self.link_id = 0
        self.verifier: mavsign.Verifier | None = None   # MAVLink 2 signing on this link when set

    def set_signing_key(self, key: bytes | None, max_skew_s: float = 60.0) -> None:
        """Sign what this link sends and drop unsigned or badly signed frames (None: signing off)."""
        if key is None:
            self.tx.signing.sign_outgoing = False
            self.tx.signing.secret_key = None
            self.verifier = None
            return
        mavsign.enable_signing(self.tx, key, self.link_id, time.time())
        self.verifier = mavsign.Verifier(key, max_skew_s)

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def write(self, buf: bytes) -> None:  # file-like sink for pymavlink's send()
        try:
            self.sock.sendto(buf, self.reply_to or self.remote)
            self.sent += 1
        except ConnectionRefusedError:
            self.send_errors += 1
            self.refused = True    # nobody listens at the remote (ICMP port unreachable)
        except OSError:
            self.send_errors += 1  # buffer full: telemetry is lossy

    def close(self) -> None:
        self.sock.close()


@dataclass
class TelemetryState:
    """The vehicle state the MAVLink layer reports (true state plus optional sensor noise)."""

    t_s: float
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    quat_wxyz: np.ndarray
    omega_radps: np.ndarray
    thrust: float


class MavlinkVehicle:
    """A PX4- or ArduCopter-like vehicle: heartbeat, commands, parameters, setpoints, telemetry, failsafes."""

    def __init__(self, index: int, sysid: int, stack, world, links: list[Link],
                 epoch_unix_s: float, double_mode_ack: bool = True, personality: Personality | None = None):
        self.index = index
        self.pers = personality or Px4Personality()
        self.sysid = sysid
        self.stack = stack
        self.world = world
        self.links = links
        self.epoch_unix_s = epoch_unix_s
        self.stats: Counter = Counter()
        self._reported_drops = 0
        self._next_status_s = STATUS_REPORT_PERIOD_S
        self.telemetry: TelemetryState | None = None
        self._last_shown = (stack.mode, stack.armed)
        self.double_mode_ack = double_mode_ack and self.pers.two_mode_acks
        self._deferred_acks: list = []
        self.accept_setup_signing = False   # SETUP_SIGNING from the network provisions a key only if set

    @property
    def home_geo(self) -> tuple[float, float, float]:
        return self.world.ned_to_geodetic(self.stack.home_ned_m)

    # -- receiving ---------------------------------------------------------------------------
    def poll(self, t_s: float) -> None:
        """Drain every link's socket; handle at most MAX_DATAGRAMS_PER_TICK per link."""
        for link in self.links:
            if link.verifier is not None:
                mavsign.stamp(link.tx, time.time())   # signing timestamps follow the wall clock
            handled = 0
            while True:
                try:
                    data, addr = link.sock.recvfrom(65535)
                except BlockingIOError:
                    break
                except OSError as exc:  # ICMP port unreachable from an earlier send: not an input
                    if exc.errno in (errno.ECONNREFUSED, errno.ECONNRESET):
                        link.refused = True
                        continue
                    raise
                if handled >= MAX_DATAGRAMS_PER_TICK:
                    self.stats["dropped_flood"] += 1
                    continue
                handled += 1
                self._on_datagram(link, data, addr, t_s)

    def _on_datagram(self, link: Link, data: bytes, addr, t_s: float) -> None:
        # over UDP a frame never spans datagrams: parse each on its own, so that a truncated or
        # corrupt datagram cannot poison the next one
        if len(link.rx.buf) - link.rx.buf_index > 0:
            self.stats["dropped_malformed"] += 1
        link.rx.buf = bytearray()
        link.rx.buf_index = 0
        link.rx.expected_length = mav.HEADER_LEN_V1 + 2
        link.rx.have_prefix_error = False
        try:
            msgs = link.rx.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises on some corrupt input even in robust mode
            self.stats["dropped_malformed"] += 1
            log.debug("sysid %d: unparseable datagram (%s)", self.sysid, exc)
            link.rx.buf = bytearray()
            link.rx.buf_index = 0
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.stats["dropped_malformed"] += 1
                continue
            if msg.get_type().startswith("UNKNOWN"):
                self.stats["ignored_unknown_msgid"] += 1  # id not in the dialect: CRC cannot be checked
                continue
            if link.verifier is not None:   # signature first: nothing in a forged frame is believed
                verdict = link.verifier.verify(msg.get_msgbuf(), time.time())
                if verdict is mavsign.Verdict.REORDERED and msg.get_type() in _SETPOINT_MSGS:
                    self.stats["dropped_reordered_setpoint"] += 1   # a newer setpoint was applied already
                    continue
                if verdict not in (mavsign.Verdict.OK, mavsign.Verdict.REORDERED):
                    self.stats[f"dropped_sig_{verdict.value}"] += 1
                    continue
            if link.remote == addr:
                link.remote_heard_s = t_s
            elif link.refused and t_s - link.remote_heard_s > PARTNER_TIMEOUT_S:
                # telemetry follows a new partner only when nobody listens at the current remote
                # and it has been quiet (the configured port stays the partner otherwise, like PX4)
                log.info("sysid %d %s link: partner is now %s:%d", self.sysid, link.name, *addr)
                link.remote, link.remote_heard_s, link.refused = addr, t_s, False
            self.stats["rx_messages"] += 1
            link.reply_to = addr
            try:
                self._dispatch(link, msg, t_s)
            except Exception:  # a bug in one handler must not take the vehicle down
                self.stats["dropped_handler_error"] += 1
                log.exception("sysid %d: error handling %s", self.sysid, msg.get_type())
            finally:
                link.reply_to = None

    def _for_me(self, msg, comp_ok=(0, 1)) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, self.sysid) or tc not in comp_ok:
            self.stats["ignored_other_target"] += 1
            return False
        return True

    def _dispatch(self, link: Link, msg, t_s: float) -> None:
        mid = msg.get_msgId()
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            self.stats["rx_heartbeats"] += 1
            self.stack.on_heartbeat(msg.get_srcSystem(), t_s)
        elif mid in (mav.MAVLINK_MSG_ID_COMMAND_LONG, mav.MAVLINK_MSG_ID_COMMAND_INT):
            if self._for_me(msg):
                self._on_command(link, msg, t_s)
        elif mid == mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            if self._for_me(msg):
                self._on_attitude_target(msg, t_s)
        elif mid == mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            if self._for_me(msg):
                self._on_position_target(msg, t_s)
        elif mid == mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            if self._for_me(msg):
                for i, name in enumerate(self.stack.params):
                    self._send_param(link, name, i)
        elif mid == mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if self._for_me(msg):
                self._on_param_read(link, msg)
        elif mid == mav.MAVLINK_MSG_ID_PARAM_SET:
            if self._for_me(msg):
                self._on_param_set(link, msg)
        elif mid == mav.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            if self._for_me(msg):
                link.tx.send(link.tx.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                         getattr(msg, "mission_type", 0)))
        elif mid == mav.MAVLINK_MSG_ID_MISSION_CLEAR_ALL:
            if self._for_me(msg):
                self._mission_ack(link, msg, mav.MAV_MISSION_ACCEPTED)
        elif mid == mav.MAVLINK_MSG_ID_MISSION_COUNT:
            if self._for_me(msg):
                self._mission_ack(link, msg, mav.MAV_MISSION_ACCEPTED if msg.count == 0
                                  else mav.MAV_MISSION_UNSUPPORTED)
        elif mid == mav.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0:
                link.tx.send(link.tx.timesync_encode(int(t_s * 1e9), msg.ts1))
        elif mid == mav.MAVLINK_MSG_ID_PING:
            if msg.target_system == 0:
                link.tx.send(link.tx.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                 msg.get_srcComponent()))
        elif mid == mav.MAVLINK_MSG_ID_SETUP_SIGNING:
            self._on_setup_signing(link, msg)
        elif mid == mav.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL:
            if msg.target_system in (0, self.sysid):
                self._ftp_nak(link, msg)
        else:
            self.stats["rx_unhandled"] += 1

    def _on_setup_signing(self, link: Link, msg) -> None:
        """SETUP_SIGNING (256): install the key on every link (all-zero key: signing off).

        Only with ``accept_setup_signing`` (``--accept-setup-signing``); once a key is set, a new one is
        only taken from a frame signed with the current key (unsigned ones were dropped before here).
        """
        if not self.accept_setup_signing or not self._for_me(msg):
            self.stats["ignored_setup_signing"] += 1
            return
        key, _ = mavsign.parse_setup_signing(msg)
        for lk in self.links:
            lk.set_signing_key(key)
        self.stats["setup_signing"] += 1
        log.info("sysid %d: signing %s by SETUP_SIGNING", self.sysid, "off" if key is None else "on")

    # -- commands ----------------------------------------------------------------------------
    def _ack(self, link: Link, msg, command: int, verdict: Verdict, count: bool = True) -> None:
        result = {Verdict.ACCEPTED: mav.MAV_RESULT_ACCEPTED,
                  Verdict.TEMPORARILY_REJECTED: mav.MAV_RESULT_TEMPORARILY_REJECTED,
                  Verdict.DENIED: mav.MAV_RESULT_DENIED, Verdict.UNSUPPORTED: mav.MAV_RESULT_UNSUPPORTED,
                  Verdict.FAILED: mav.MAV_RESULT_FAILED}[verdict]
        link.tx.send(link.tx.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                msg.get_srcComponent()))
        if count:
            self.stats[f"cmd_{command}_{verdict.name.lower()}"] += 1

    def _on_command(self, link: Link, msg, t_s: float) -> None:
        cmd = msg.command
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if msg.get_msgId() == mav.MAVLINK_MSG_ID_COMMAND_INT:
            p += [msg.x * 1e-7, msg.y * 1e-7, msg.z]
        else:
            p += [msg.param5, msg.param6, msg.param7]
        tel = self.telemetry
        pos, yaw = tel.pos_ned_m, _yaw(tel.quat_wxyz)
        st = self.stack
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]) or p[0] not in (0.0, 1.0):
                verdict = Verdict.DENIED
            else:
                verdict = st.request_arm(p[0] == 1.0, p[1] == FORCE_MAGIC, t_s)
        elif cmd == mav.MAV_CMD_DO_SET_MODE:
            if self.double_mode_ack:
                # PX4: the MAVLink receiver acks at once, the commander's verdict follows as a second ack
                self._ack(link, msg, cmd, Verdict.ACCEPTED, count=False)
            mode = self.pers.decode_mode(p[0], p[1], p[2])
            if mode is None:
                st.events.append(f"Mode change denied: unsupported mode {p[1]}/{p[2]}")
                verdict = self.pers.refused_mode_verdict
            else:
                verdict = st.request_mode(mode, pos, yaw, t_s)
            if self.double_mode_ack:
                self._deferred_acks.append((t_s + MODE_VERDICT_DELAY_S, link, link.reply_to, msg, cmd, verdict))
                self.stats[f"cmd_{cmd}_{verdict.name.lower()}"] += 1
                return
        elif cmd == mav.MAV_CMD_NAV_TAKEOFF:
            alt_rel = self.pers.takeoff_alt_above_home_m(p[6], self.home_geo[2])
            verdict = st.request_takeoff(alt_rel, pos, yaw, t_s)
        elif cmd == mav.MAV_CMD_NAV_LAND:
            verdict = st.request_land(pos, yaw, t_s)
        elif cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            verdict = st.request_rtl(pos, yaw, t_s)
        elif cmd == mav.MAV_CMD_NAV_LOITER_UNLIM:
            verdict = st.request_hold(pos, yaw, t_s)
        elif cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            verdict = self._set_interval(link, p[0], p[1])
        elif cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            verdict = Verdict.ACCEPTED if math.isfinite(p[0]) and self._can_send(int(p[0])) else Verdict.DENIED
            self._ack(link, msg, cmd, verdict)
            if verdict == Verdict.ACCEPTED:
                self._send_message(link, int(p[0]), t_s)
            return
        elif cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(link, msg, cmd, Verdict.ACCEPTED)
            self._send_message(link, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, t_s)
            return
        elif cmd == mav.MAV_CMD_GET_HOME_POSITION:
            self._ack(link, msg, cmd, Verdict.ACCEPTED)
            self._send_message(link, mav.MAVLINK_MSG_ID_HOME_POSITION, t_s)
            return
        else:
            verdict = Verdict.UNSUPPORTED
        self._ack(link, msg, cmd, verdict)

    def _can_send(self, mid: int) -> bool:
        return mid in DEFAULT_RATES_HZ or mid in ON_REQUEST or mid in self.pers.on_request_msgs

    def _set_interval(self, link: Link, mid_f: float, interval_us: float) -> Verdict:
        if not _finite(mid_f, interval_us):
            return Verdict.DENIED
        mid = int(mid_f)
        if not self._can_send(mid) or mid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return Verdict.UNSUPPORTED
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            return Verdict.DENIED  # as PX4: the heartbeat stays at 1 Hz
        if interval_us < 0:
            link.intervals_s.pop(mid, None)
        elif interval_us == 0:
            if mid in DEFAULT_RATES_HZ and mid not in self.pers.not_streamed:
                link.intervals_s[mid] = 1.0 / DEFAULT_RATES_HZ[mid]
            else:
                link.intervals_s.pop(mid, None)
        else:
            link.intervals_s[mid] = max(interval_us * 1e-6, 1.0 / 250.0)
            link.next_due[mid] = 0.0
        link.next_any_due = 0.0
        return Verdict.ACCEPTED

    # -- setpoints ---------------------------------------------------------------------------
    def _on_attitude_target(self, msg, t_s: float) -> None:
        mask = msg.type_mask
        q = np.array(msg.q, float)
        rates = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate], float)
        att_ignored = bool(mask & 0x80)
        thrust_ignored = bool(mask & 0x40)
        rate_used = np.array([not (mask & 1), not (mask & 2), not (mask & 4)])
        pers = self.pers
        if (thrust_ignored and not pers.thrust_ignore_ok) or (
                not pers.partial_rate_mask_ok and 0 < int(np.sum(rate_used)) < 3):
            self.stats["dropped_invalid_setpoint"] += 1   # ArduPilot refuses these
            return
        if not att_ignored:
            n = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else math.nan
            if not abs(n - 1.0) < pers.quat_norm_tol:
                self.stats["dropped_invalid_setpoint"] += 1
                return
            q = q / n
        if not np.all(np.isfinite(rates[rate_used])) or (not thrust_ignored and not (
                math.isfinite(msg.thrust) and -1e-3 <= msg.thrust <= 1.0 + 1e-3)):
            self.stats["dropped_invalid_setpoint"] += 1
            return
        if att_ignored and not np.all(rate_used):
            self.stats["dropped_invalid_setpoint"] += 1  # neither attitude nor full rates: meaningless
            return
        rates = np.where(rate_used, np.nan_to_num(rates), 0.0)
        if self.stack.on_attitude_setpoint(AttitudeSetpoint(
                t_s, None if att_ignored else q, rates, bool(np.any(rate_used)),
                None if thrust_ignored else float(np.clip(msg.thrust, 0.0, 1.0)))):
            self.stats["rx_setpoints"] += 1
        else:
            self.stats["ignored_setpoint_wrong_mode"] += 1

    def _on_position_target(self, msg, t_s: float) -> None:
        if msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
            self.stats["dropped_invalid_setpoint"] += 1
            return
        m = msg.type_mask
        pos = np.array([msg.x, msg.y, msg.z], float)
        vel = np.array([msg.vx, msg.vy, msg.vz], float)
        pos_used = not (m & 0b111)
        vel_used = not (m & 0b111000)
        yaw_used = not (m & 0x400)
        if (pos_used and not np.all(np.isfinite(pos))) or (vel_used and not np.all(np.isfinite(vel))) or (
                yaw_used and not math.isfinite(msg.yaw)) or not (pos_used or vel_used):
            self.stats["dropped_invalid_setpoint"] += 1
            return
        # setpoints are in the vehicle's local frame (the EKF origin), like LOCAL_POSITION_NED
        origin = self.stack.origin_ned_m
        if self.stack.on_position_setpoint(PositionSetpoint(
                t_s, pos + origin if pos_used else np.full(3, np.nan), vel if vel_used else np.full(3, np.nan),
                msg.yaw if yaw_used else math.nan)):
            self.stats["rx_setpoints"] += 1
        else:
            self.stats["ignored_setpoint_wrong_mode"] += 1

    # -- parameters --------------------------------------------------------------------------
    def _send_param(self, link: Link, name: str, index: int) -> None:
        value, kind = self.stack.params[name]
        link.tx.send(link.tx.param_value_encode(name.encode(), self.pers.encode_param(value, kind),
                                                self.pers.param_type(kind), len(self.stack.params), index))

    def _param_error(self, link: Link, msg, name: bytes, index: int) -> None:
        if not self.pers.answers_unknown_params:
            self.stats["unknown_param_unanswered"] += 1   # ArduPilot: no answer at all
            return
        link.tx.send(link.tx.param_error_encode(msg.get_srcSystem(), msg.get_srcComponent(), name, index,
                                                mav.MAV_PARAM_ERROR_DOES_NOT_EXIST))

    def _on_param_read(self, link: Link, msg) -> None:
        names = list(self.stack.params)
        pid = _param_id(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._send_param(link, names[msg.param_index], msg.param_index)
            else:
                self._param_error(link, msg, b"", msg.param_index)
        elif pid in self.stack.params:
            self._send_param(link, pid, names.index(pid))
        else:
            self._param_error(link, msg, pid.encode(), -1)

    def _on_param_set(self, link: Link, msg) -> None:
        pid = _param_id(msg.param_id)
        if pid not in self.stack.params:
            self._param_error(link, msg, pid.encode(), -1)
            return
        kind = self.stack.params[pid][1]
        value = self.pers.decode_param(msg.param_value, msg.param_type, kind)
        if self.stack.set_param(pid, value):
            log.info("sysid %d: %s = %s", self.sysid, pid, value)
        else:
            self.stats["dropped_invalid_param"] += 1
        self._send_param(link, pid, list(self.stack.params).index(pid))

    def _mission_ack(self, link: Link, msg, result: int) -> None:
        link.tx.send(link.tx.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result,
                                                getattr(msg, "mission_type", 0)))

    def _ftp_nak(self, link: Link, msg) -> None:
        req = bytes(msg.payload)
        seq = struct.unpack_from("<H", req, 0)[0] if len(req) >= 2 else 0
        session = req[2] if len(req) > 2 else 0
        opcode = req[3] if len(req) > 3 else 0
        payload = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, FTP_OPCODE_NAK, 1, opcode, 0, 0, 0)
        payload += bytes([FTP_ERR_UNKNOWN_COMMAND])
        payload = payload.ljust(251, b"\0")
        link.tx.send(link.tx.file_transfer_protocol_encode(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                           list(payload)))

    # -- telemetry ---------------------------------------------------------------------------
    def send_telemetry(self, t_s: float) -> None:
        """Send every stream whose interval has elapsed (sim time), on every link.

        A mode or arming change is announced by an extra heartbeat at once (clients such as MAVSDK
        give up on offboard if the heartbeat does not show it within a few seconds).
        """
        st = self.stack
        while self._deferred_acks and self._deferred_acks[0][0] <= t_s:
            _, link, addr, msg, cmd, verdict = self._deferred_acks.pop(0)
            link.reply_to = addr
            try:
                self._ack(link, msg, cmd, verdict, count=False)
            finally:
                link.reply_to = None
        for link in self.links:
            if link.verifier is not None:
                mavsign.stamp(link.tx, time.time())
        shown = (st.mode, st.armed)
        if shown != self._last_shown:
            self._last_shown = shown
            for link in self.links:
                self._send_message(link, mav.MAVLINK_MSG_ID_HEARTBEAT, t_s)
        for link in self.links:
            if t_s + 1e-9 < link.next_any_due:
                continue
            soonest = math.inf
            for mid, interval in link.intervals_s.items():
                due = link.next_due.get(mid, 0.0)
                if t_s + 1e-9 >= due:
                    due += interval
                    if due <= t_s:
                        due = t_s + interval
                    link.next_due[mid] = due
                    self._send_message(link, mid, t_s)
                soonest = min(soonest, due)
            link.next_any_due = soonest
        events = self.stack.events
        if events:
            for text in events:
                log.info("sysid %d: %s", self.sysid, text)
                self.statustext(text, mav.MAV_SEVERITY_INFO)
            events.clear()
        if t_s >= self._next_status_s:
            self._next_status_s = t_s + STATUS_REPORT_PERIOD_S
            drops = sum(v for k, v in self.stats.items() if k.startswith("dropped") or k.startswith("ignored"))
            if drops > self._reported_drops:
                detail = ", ".join(f"{k}={v}" for k, v in sorted(self.stats.items())
                                   if k.startswith("dropped") or k.startswith("ignored"))
                log.warning("sysid %d: dropped input so far: %s", self.sysid, detail)
                self.statustext(f"Dropped {drops - self._reported_drops} bad/foreign msgs", mav.MAV_SEVERITY_WARNING)
                self._reported_drops = drops

    def statustext(self, text: str, severity: int) -> None:
        for link in self.links:
            link.tx.send(link.tx.statustext_encode(severity, text.encode()[:50]))

    def _send_message(self, link: Link, mid: int, t_s: float) -> None:
        tel, st, tx = self.telemetry, self.stack, link.tx
        tb = int(t_s * 1000) & 0xFFFFFFFF
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            tx.send(tx.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, self.pers.mav_autopilot, self.pers.base_mode(st),
                                        st.mode.custom_mode, self.pers.system_status(st)))
        elif mid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            health = SENSORS | (mav.MAV_SYS_STATUS_PREARM_CHECK if st.prearm_ok else 0)
            present = SENSORS | mav.MAV_SYS_STATUS_PREARM_CHECK
            tx.send(tx.sys_status_encode(present, present, health, 200, 16200, 120 if st.armed else 5, 95,
                                         0, 0, 0, 0, 0, 0))
        elif mid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            tx.send(tx.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, int(st.landed_state())))
        elif mid == mav.MAVLINK_MSG_ID_ATTITUDE:
            r, p, y = _euler(tel.quat_wxyz)
            w = tel.omega_radps
            tx.send(tx.attitude_encode(tb, r, p, y, w[0], w[1], w[2]))
        elif mid == mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            q, w = tel.quat_wxyz, tel.omega_radps
            tx.send(tx.attitude_quaternion_encode(tb, q[0], q[1], q[2], q[3], w[0], w[1], w[2]))
        elif mid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if not st.local_position_valid:
                return
            p = tel.pos_ned_m - st.origin_ned_m  # local frame: relative to the EKF origin
            v = tel.vel_ned_mps
            tx.send(tx.local_position_ned_encode(tb, p[0], p[1], p[2], v[0], v[1], v[2]))
        elif mid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            if not st.global_position_valid:
                return
            lat, lon, alt = self.world.ned_to_geodetic(tel.pos_ned_m)
            v = tel.vel_ned_mps
            hdg = int((math.degrees(_yaw(tel.quat_wxyz)) % 360.0) * 100)
            tx.send(tx.global_position_int_encode(tb, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                                                  int((st.home_ned_m[2] - tel.pos_ned_m[2]) * 1000),
                                                  _i16(v[0] * 100), _i16(v[1] * 100), _i16(v[2] * 100), hdg))
        elif mid == mav.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon, alt = self.world.ned_to_geodetic(tel.pos_ned_m)
            spd = int(np.hypot(tel.vel_ned_mps[0], tel.vel_ned_mps[1]) * 100)
            tx.send(tx.gps_raw_int_encode(int(t_s * 1e6), mav.GPS_FIX_TYPE_3D_FIX, int(lat * 1e7), int(lon * 1e7),
                                          int(alt * 1000), 80, 120, spd, 65535, 14))
        elif mid == mav.MAVLINK_MSG_ID_BATTERY_STATUS:
            tx.send(tx.battery_status_encode(0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 2500,
                                             [4050] * 4 + [65535] * 6, 1200 if st.armed else 50, -1, -1, 95))
        elif mid == mav.MAVLINK_MSG_ID_SYSTEM_TIME:
            tx.send(tx.system_time_encode(int((self.epoch_unix_s + t_s) * 1e6), tb))
        elif mid == mav.MAVLINK_MSG_ID_VFR_HUD:
            lat, lon, alt = self.world.ned_to_geodetic(tel.pos_ned_m)
            spd = float(np.hypot(tel.vel_ned_mps[0], tel.vel_ned_mps[1]))
            hdg = int(math.degrees(_yaw(tel.quat_wxyz)) % 360.0)
            tx.send(tx.vfr_hud_encode(spd, spd, hdg, int(tel.thrust * 100), alt, -tel.vel_ned_mps[2]))
        elif mid == mav.MAVLINK_MSG_ID_ATTITUDE_TARGET:
            sp = st.attitude_target_echo()
            if sp is not None:
                q = sp.quat_wxyz if sp.quat_wxyz is not None else np.array([1.0, 0, 0, 0])
                mask = 0 if sp.rates_used else 7
                if sp.quat_wxyz is None:
                    mask |= 0x80
                tx.send(tx.attitude_target_encode(tb, mask, q.tolist(), *sp.rates_radps.tolist(), st.last_thrust))
        elif mid == mav.MAVLINK_MSG_ID_HOME_POSITION:
            if st.home_valid:
                lat, lon, alt = self.home_geo
                h = st.home_ned_m - st.origin_ned_m   # home in the local frame
                tx.send(tx.home_position_encode(int(lat * 1e7), int(lon * 1e7), int(alt * 1000), h[0], h[1], h[2],
                                                [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(t_s * 1e6)))
        elif mid == mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            if st.home_valid:   # the local frame's origin, geodetic (both autopilots set it with the EKF origin)
                lat, lon, alt = self.world.ned_to_geodetic(st.origin_ned_m)
                tx.send(tx.gps_global_origin_encode(int(lat * 1e7), int(lon * 1e7), int(alt * 1000), int(t_s * 1e6)))
        elif mid == EKF_STATUS_REPORT and EKF_STATUS_REPORT in self.pers.on_request_msgs:
            self._send_ekf_status(tx, st)
        elif mid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            tx.send(tx.autopilot_version_encode(self.pers.capabilities, self.pers.version_word(), 0, 0, 0,
                                                [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x11, 0x5F1E0000 + self.sysid))


    @staticmethod
    def _send_ekf_status(tx, st) -> None:
        """EKF_STATUS_REPORT (ArduPilot): attitude and vertical from boot, horizontal once ready."""
        flags = 1 | 4 | 32                       # ATTITUDE, VELOCITY_VERT, POS_VERT_ABS
        if st.ready:
            flags |= 2 | 8 | 16 | 256 | 512     # VELOCITY_HORIZ, POS_HORIZ_REL/ABS, PRED_POS_HORIZ_REL/ABS
            var = 0.05
        else:
            flags |= 128                         # CONST_POS_MODE: no GPS yet
            var = 0.9
        tx.send(tx.ekf_status_report_encode(flags, var, var, var, var, 0.0))


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return raw.split("\0", 1)[0]


def _i16(v: float) -> int:
    return int(max(-32768, min(32767, v)))


def _yaw(q) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _euler(q):
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw
