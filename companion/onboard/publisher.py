"""What a companion tells the fleet: its state, status and plans on Zenoh.

``Publisher`` is one part of ``CompanionService`` (``companion/onboard/service.py``): the publisher
thread (``_publisher``) sends the vehicle's world state at ``state_rate_hz`` and its status (phase,
failsafe, solve time and status, link age, setpoint rate, loss behaviour, drop counters) every
``state_rate_hz / status_rate_hz`` states, and keeps the vehicle's own fresh states from the formation
start on (``_own_track``: the leader's flown path for its finish check); ``_publish_plan`` sends a new
plan, ``_publish_failure`` a thread failure at once. A silent vehicle (``stop`` fault) publishes
nothing; a stale position is never published as current.
"""
from __future__ import annotations

import logging
import math
import re

from companion.onboard.events import _clean
from companion.core.elements import Trajectory
from companion.core.frames import euler_from_quat
from companion.onboard.mavlink_link import FlightMode as LinkMode
from companion.onboard.messages import DROPS_MAX_REASONS, Failsafe, FlightMode, PlanMsg, StateMsg, StatusMsg

log = logging.getLogger(__name__)


_MODE_MAP = {LinkMode.MANUAL: FlightMode.MANUAL, LinkMode.ALTCTL: FlightMode.POSITION,
             LinkMode.POSCTL: FlightMode.POSITION, LinkMode.OFFBOARD: FlightMode.OFFBOARD,
             LinkMode.GUIDED: FlightMode.OFFBOARD, LinkMode.HOLD: FlightMode.HOLD,
             LinkMode.TAKEOFF: FlightMode.TAKEOFF, LinkMode.LAND: FlightMode.LAND, LinkMode.RTL: FlightMode.RTL,
             LinkMode.UNKNOWN: FlightMode.UNKNOWN}


class Publisher:
    """The state/status/plan publication of ``CompanionService`` (uses its link, bus, phase and streamer)."""

    # -- publisher thread -----------------------------------------------------------------------------------
    def _world_state(self):
        tel = self.link.telemetry()
        if tel.pos_ned_m is None or tel.vel_ned_mps is None:
            return tel, None, None, 0.0
        yaw = euler_from_quat(tel.quat_wxyz)[2] if tel.quat_wxyz is not None else 0.0
        return tel, self.frame.to_world(tel.pos_ned_m), tel.vel_ned_mps.copy(), float(yaw)

    def _publisher(self) -> None:
        period = 1.0 / self.opts.state_rate_hz
        every = max(1, int(round(self.opts.state_rate_hz / self.opts.status_rate_hz)))
        k = 0
        next_s = self.clock()
        win_t, win_sent = self.clock(), 0
        while not self._pub_stop.is_set():
            tel, pos, vel, yaw = self._world_state()
            vt = tel.vehicle_time_unix_s
            fresh = pos is not None and vt is not None and tel.pos_age_s <= self.opts.pos_max_age_s
            t0 = self.t_formation0
            if fresh and t0 is not None and vt >= t0:
                self._own_track.append((float(vt), pos.copy()))   # the flown path (finish check)
            if not self.silent and fresh:
                # a stale position is never published as if it were current (peers age it by arrival)
                self.bus.publish_state(StateMsg(self.cfg.name, vt, pos, vel, yaw, self.cfg.role,
                                                _MODE_MAP.get(tel.mode, FlightMode.OTHER), tel.armed, self.phase))
            k += 1
            if k % every == 0:
                now = self.clock()
                st = self.streamer.stats() if self.streamer is not None else None
                running = self.streamer is not None and self.streamer.running
                sent = st.sent if st is not None else 0
                rate = (sent - win_sent) / (now - win_t) if now > win_t else 0.0
                full_window = running and getattr(self, "_win_running", False)
                self._win_running = running
                win_t, win_sent = now, sent
                self._rate_hz = rate if running else 0.0
                hb = tel.heartbeat_age_s if math.isfinite(tel.heartbeat_age_s) else None
                solve_ms = status = None
                if self.last_solve is not None:
                    solve_ms, status = self.last_solve[0] * 1e3, self.last_solve[1]
                if not self.silent and vt is not None:
                    self.bus.publish_status(StatusMsg(self.cfg.name, vt, self.phase, self.failsafe, solve_ms, status,
                                                      hb, max(0.0, self._rate_hz), st.overruns if st else 0,
                                                      self.detail[:200], self.loss.action, self.loss.return_alt_m,
                                                      self.loss.home_ned_m, drops=self._drop_counts(),
                                                      loss_after_s=self.loss.after_s))
                self.events.write("status", t_v=vt, phase=self.phase.value, failsafe=self.failsafe.value,
                                  pos=pos, mode=tel.mode.name, armed=tel.armed, sp_rate_hz=round(rate, 2),
                                  sp_window_full=full_window, sent=sent, overruns=st.overruns if st else 0,
                                  jitter_p99_ms=_clean(st.jitter_p99_ms) if st else None,
                                  hover_thrust=round(self.ctrl.hover_thrust_frac, 4), link_age_s=hb,
                                  drops={k: v for k, v in self._drop_counts().items() if v})
                # the human log gets the same heartbeat, so it too shows how far a killed process got
                log.info("status: phase %s, failsafe %s, mode %s, setpoints %.1f Hz, link age %s, solve %s, "
                         "drops %d", self.phase.value, self.failsafe.value, tel.mode.name, rate,
                         "-" if hb is None else f"{hb:.2f} s",
                         "-" if status is None else f"{solve_ms:.0f} ms {status.value}",
                         sum(self._drop_counts().values()))
            next_s += period
            self._pub_stop.wait(max(0.0, next_s - self.clock()))

    def _drop_counts(self) -> dict[str, int]:
        """Dropped input by reason for the status message: the bus' and, if it counts any, the link's."""
        drops = dict(self.bus.drop_counts()) if hasattr(self.bus, "drop_counts") else {}
        link_drops = getattr(self.link, "drop_counts", None)
        if callable(link_drops):
            drops.update(link_drops())
        # only what StatusMsg accepts (a bad counter must never stop the publisher thread)
        ok = {k: v for k, v in drops.items() if isinstance(k, str) and re.fullmatch(r"[a-z0-9_]{1,40}", k)
              and isinstance(v, int) and not isinstance(v, bool) and v >= 0}
        return dict(sorted(ok.items())[:DROPS_MAX_REASONS])

    def _publish_failure(self, why: str) -> None:
        """Tell the fleet at once (the publisher itself may be the thread that died)."""
        try:
            vt = self.link.vehicle_time_unix_s() if self.link is not None else None
            if self.bus is not None and vt is not None and not self.silent:
                self.bus.publish_status(StatusMsg(self.cfg.name, vt, self.phase, Failsafe.THREAD_FAILED,
                                                  detail=why))
        except Exception:  # noqa: BLE001 - best effort: the land request is what matters
            log.exception("could not publish the thread failure")

    def _publish_plan(self, vt: float, traj: Trajectory, seq: int | None = None) -> None:
        """Send a plan (``seq``: its number, default the current ``plan_seq``)."""
        if self.silent or not self.publish_plans:
            return
        self.bus.publish_plan(PlanMsg.from_trajectory(self.cfg.name, vt, self.plan_seq if seq is None else seq, traj))
