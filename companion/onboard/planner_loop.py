"""The planner thread of a companion: one formation step per re-plan period, and what it does with it.

``PlannerLoop`` is one part of ``CompanionService`` (``companion/onboard/service.py``). ``_build_planner``
makes the leader's ``LeaderPlanner`` (and its initial plan) or the follower's ``FollowerMPC`` before
anything connects; ``_planner_loop`` calls ``_plan_tick`` every ``replan_period_s`` of vehicle time,
which runs the pure formation step (``companion.core.formation.leader_step`` / ``follower_step``) on the
latest states and plans from the bus (``peer_views_from_bus``), adopts its plan, logs its solve and
decision and asks the supervisor to land on a landing action. The leader keeps its flown history
(``core.history.History``) and decides when the formation has finished (``_check_finish``, with
``companion.core.arrival``: the metrics' definition, on its own state history); a follower
that succeeds a lost leader flies the leader's last plan and finishes the formation as the leader would.
The plan keeper thread (``_plan_keeper``) re-sends the plan being flown when the planner has published
none for ``timeouts.plan_heartbeat_s`` (a long solve), until that plan runs out.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time

import numpy as np

from companion.core import formation
from companion.core.arrival import arrival
from companion.core.lost import LossBehaviour, PeerMode
from companion.onboard import codecache, safety
from companion.onboard.bus import Kind
from companion.onboard.events import _clean, traj_b64
from companion.onboard.solve_timing import SolveTimer
from companion.core.elements import Trajectory, TrajState
from companion.onboard.messages import FlightMode, Phase
from companion.onboard.supervisor import StartupError

log = logging.getLogger(__name__)


_PEER_MODE = {FlightMode.OFFBOARD: PeerMode.OFFBOARD, FlightMode.HOLD: PeerMode.HOLD, FlightMode.LAND: PeerMode.LAND,
              FlightMode.RTL: PeerMode.RETURN}


Neighbours = formation.Obstacles   # the other vehicles as this follower's MPC sees them (eq. 6.3)


def peer_views_from_bus(bus, names, now_s: float, leader_name: str | None = None) -> dict[str, formation.PeerView]:
    """What the bus knows of each peer in ``names`` (``formation.PeerView``); ``now_s`` is the bus clock
    (local monotonic). A peer that published a plan but never a state stands where that plan put it
    when it was published. ``state_plan`` is the plan that was its latest when its latest state came (the
    bus' ``plan_at_last_state``): a silent peer's autopilot keeps flying that one."""
    alive = bus.alive_peers()
    out = {}
    for n in names:
        st = bus.last_received(n, Kind.STATE)
        pl = bus.last_received(n, Kind.PLAN)
        pos = None
        if st is not None:
            pos = np.asarray(st.msg.pos_ned_m, float)
        elif pl is not None:
            pos = np.asarray(pl.msg.trajectory.sample(pl.msg.t_s).pos_ned_m, float)
        at_state = getattr(bus, "plan_at_last_state", None)
        ps = at_state(n) if at_state is not None and st is not None else None
        sts = bus.last_received(n, Kind.STATUS)
        loss = LossBehaviour() if sts is None else LossBehaviour(sts.msg.loss_action, sts.msg.return_alt_m,
                                                                 sts.msg.home_ned_m, sts.msg.loss_after_s)
        out[n] = formation.PeerView(
            n, pos, None if st is None else now_s - st.recv_s, None if pl is None else pl.msg.trajectory,
            None if pl is None else now_s - pl.recv_s, alive=n in alive,
            planning=st is None or st.msg.phase not in safety.NOT_PLANNING_PHASES, is_leader=n == leader_name,
            vel_ned_mps=None if st is None else np.asarray(st.msg.vel_ned_mps, float),
            mode=PeerMode.OTHER if st is None else _PEER_MODE.get(st.msg.mode, PeerMode.OTHER), loss=loss,
            state_plan=None if ps is None else ps.msg.trajectory, state_t_s=None if st is None else float(st.msg.t_s))
    return out


def neighbours_from_bus(bus, names, now_s: float, timeouts) -> Neighbours:
    """The peers in ``names`` as obstacles (``formation.peer_obstacles``) from the bus' latest values.

    Fresh, alive, planning peers contribute their published plan; stale, dead, stopped or plan-less
    peers heard before are static obstacles at their last known state position; unknown ones nothing.
    ``now_s`` is the bus clock (local monotonic).
    """
    views = peer_views_from_bus(bus, names, now_s)
    cfg = formation.StepConfig((0.0, 0.0, 0.0), 0.0, peer_stale_s=timeouts.peer_stale_s,
                               plan_stale_s=timeouts.plan_stale_s)
    return formation.peer_obstacles(list(views.values()), 0.0, cfg)


def _round_or_none(x: float | None, nd: int = 3) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


class PlannerLoop:
    """The planner thread of ``CompanionService``: formation steps, plan adoption, solve and decision logs."""

    # -- set-up -----------------------------------------------------------------------------------------
    def _build_planner(self) -> None:
        sc, cfg = self.sc, self.cfg
        t0 = time.perf_counter()
        if self.is_leader:
            from companion.core.leader import LeaderPlanner

            ls = cfg.leader_settings(sc)
            self.limits = ls.limits
            self.planner = LeaderPlanner(ls, sc.obstacles)
            res = self._timer().wrap(self.planner.initial_plan)(0.0, self.hover_target, self.yaw0, self.goal)
            self._log_solve(0.0, res, used=res.status.usable, kind="initial")
            if not res.status.usable or res.trajectory is None:
                raise StartupError(f"the leader found no initial plan: {res.status.value} {res.message}")
            self.leader_initial = res
        else:
            from companion.core.follower import FollowerMPC, Slot as MpcSlot

            fs = cfg.follower_settings(sc)
            radii = {v.name: v.radius_m for v in sc.vehicles}
            others = max((r for n, r in radii.items() if n != cfg.name), default=self.spec.radius_m)
            fs = dataclasses.replace(fs, radius_m=self.spec.radius_m, neighbour_radius_m=others)
            self.limits = fs.limits
            slot = cfg.slot
            self.mpc = FollowerMPC(fs, MpcSlot(slot.p_m, slot.q_m, slot.r_m), sc.follower_boxes(),
                                  compiled=codecache.loader(fs.compiled))
        log.info("planner ready in %.2f s", time.perf_counter() - t0)

    # -- planner thread ---------------------------------------------------------------------------------------
    def _planner_loop(self) -> None:
        next_local = self.clock()
        while not self._planner_stop.is_set():
            self._plan_tick()
            rate = max(0.05, self.link.vehicle_clock.rate)
            next_local += self.period_s / rate
            now = self.clock()
            if now > next_local + self.period_s / rate:
                next_local = now   # far behind (slow solves): do not burst
            self._planner_stop.wait(max(0.0, next_local - now))

    def _send_plan(self, vt: float, traj: Trajectory) -> None:
        """Publish the plan this vehicle flies (``_publish_plan``) and remember it for ``_plan_keeper``."""
        with self._plan_lock:
            self._plan_sent = (self.clock(), vt, traj, self.plan_seq)
            self._publish_plan(vt, traj, self.plan_seq)

    def _plan_keeper(self) -> None:
        """The plan keeper thread: in formation flight, a plan not published for
        ``timeouts.plan_heartbeat_s`` (a solve still running on the planner thread) is published again:
        the same plan, number and time it was made (receivers age plans by arrival). It is still the plan
        being flown: the setpoint stream samples it until the planner adopts another. A plan that has run
        out is not re-sent (a planner that hangs is then seen as lost, as before). Logs
        ``plan_republished`` once per plan it re-sends. Ends with the planner thread."""
        every_s = self.cfg.timeouts.plan_heartbeat_s
        while not self._planner_stop.wait(every_s / 4.0):
            vt_now = self.link.vehicle_time_unix_s()
            with self._plan_lock:
                sent = self._plan_sent
                if sent is None or self.phase is not Phase.FORMATION or self.clock() - sent[0] < every_s:
                    continue
                if vt_now is None or vt_now >= sent[2].t_end_s:
                    continue          # a plan that has run out is not re-sent: the others see it age
                self._plan_sent = (self.clock(), *sent[1:])
                self._publish_plan(sent[1], sent[2], sent[3])
                self.plan_republished += 1
                first = sent[2] is not self._plan_rep_last
                self._plan_rep_last = sent[2]
            if first:       # once per plan that had to be re-sent (the count is the total so far)
                self.events.write("plan_republished", t_v=sent[1], seq=sent[3], count=self.plan_republished,
                                  vt_now=vt_now)

    def _adopt(self, plan: Trajectory) -> None:
        prev, cur = self._plans
        self._plans = (cur, plan)

    def _plan_start_state(self, t_plan: float) -> tuple[TrajState, bool]:
        """State at which the next plan starts: the current plan's prediction, or the measurement when the
        vehicle is more than ``reset_m`` away from where its plan says (returns ``(state, reset)``)."""
        cur = self._plans[1]
        pred = cur.sample(t_plan)
        tel, pos, vel, yaw = self._world_state()
        if pos is None:
            return pred, False
        now_pred = cur.sample(self.link.vehicle_time_unix_s() or t_plan)
        if float(np.linalg.norm(now_pred.pos_ned_m - pos)) <= self.opts.reset_m:
            return pred, False
        lead = max(0.0, t_plan - (self.link.vehicle_time_unix_s() or t_plan))
        return TrajState(t_plan, pos + vel * lead, vel, np.zeros(3), pred.yaw_rad, 0.0), True

    def _new_plan(self, vt: float, t_plan: float, traj: Trajectory, why: str) -> None:
        self._adopt(traj)
        self.plan_seq += 1
        self.events.write("plan", t_v=vt, t_plan=t_plan, seq=self.plan_seq, why=why, traj=traj_b64(traj))

    def _timer(self) -> SolveTimer:
        """The planner thread's ``SolveTimer``: every planner call goes through its ``wrap``."""
        if getattr(self, "solve_timer", None) is None:
            self.solve_timer = SolveTimer()
        return self.solve_timer

    def _log_solve(self, t_plan: float, res, used: bool, kind: str | None = None) -> None:
        """The JSONL ``solve`` event: the planner's result and its own ``solve_ms``, and the wall and thread
        CPU time of the planner call measured around it here (``wall_ms``/``cpu_ms``; null when the step
        made no call, e.g. the leader arriving)."""
        self.last_solve = (float(res.solve_time_s), res.status)
        kind = kind or ("replan" if getattr(res, "solved", True) else "non_solve")
        spent = self._timer().take()
        self.events.write("solve", t_v=t_plan, kind=kind, status=res.status.value,
                          solve_ms=float(res.solve_time_s) * 1e3,
                          wall_ms=None if spent is None else spent.wall_s * 1e3,
                          cpu_ms=None if spent is None else spent.cpu_s * 1e3,
                          iterations=int(res.iterations), min_clearance_m=_clean(getattr(res, "min_clearance_m", None)),
                          message=str(getattr(res, "message", ""))[:200], used=used)

    def _decision(self, d: safety.Decision, vt: float | None) -> None:
        self.failsafe = d.failsafe
        if (d.action, d.failsafe) != self._last_decision:
            self._last_decision = (d.action, d.failsafe)
            self.detail = d.reason
            self.events.write("decision", t_v=vt, action=d.action.value, failsafe=d.failsafe.value, reason=d.reason)
            log.info("decision: %s (%s): %s", d.action.value, d.failsafe.value, d.reason)

    def _apply_step(self, out: formation.StepOut, vt: float, t_plan: float, why: str,
                    views: dict | None = None) -> None:
        """Act on one formation step: log it (what it saw, what it chose and why) and its solve, adopt its
        plan, report its decision, ask to land."""
        self._mem = out.memory
        self.lost_regions = tuple(out.obstacles.regions)   # where silent peers may be (landing keeps off them)
        self._log_step(out, vt, t_plan, views)
        if out.result is not None:
            self._log_solve(t_plan, out.result, used=not out.failed)
        if out.plan is not None:
            self._new_plan(vt, t_plan, out.plan, why if out.action is formation.Action.REPLAN else out.reason)
        if out.action not in (formation.Action.WAIT, formation.Action.AT_GOAL):
            d = safety.decision_from_step(out.action, out.reason)
            self._decision(d, vt)
            if out.action in formation.LANDING_ACTIONS:
                self.land_request = (d.failsafe, d.reason)

    def _log_step(self, out: formation.StepOut, vt: float, t_plan: float, views: dict | None) -> None:
        """The JSONL ``step`` event: every formation step's action and reason, and (follower) how each peer
        entered it (its use, null when the step solved nothing; the ages of its state and plan, liveliness,
        whether it was planning, its mode) and the lost peers' regions it kept clear of (world NED corners of
        their centres' boxes, the first 8)."""
        peers = None
        if views is not None:
            uses = out.obstacles.uses
            peers = {n: {"use": uses[n].value if n in uses else None, "alive": v.alive, "planning": v.planning,
                         "state_age_s": _round_or_none(v.state_age_s), "plan_age_s": _round_or_none(v.plan_age_s),
                         "mode": v.mode.value}
                     for n, v in views.items()}
        self.events.write("step", t_v=vt, t_plan=t_plan, action=out.action.value, reason=out.reason,
                          failed=bool(out.failed), solved=out.result is not None, new_plan=out.plan is not None,
                          acting_leader=out.acting_leader, peers=peers,
                          n_predicted=len(out.obstacles.plans), n_stopped=len(out.obstacles.stopped_ned_m),
                          n_regions=len(out.obstacles.regions),
                          regions=[{"name": b.name, "lo": [round(float(x), 2) for x in b.lo_ned_m],
                                    "hi": [round(float(x), 2) for x in b.hi_ned_m]}
                                   for b in out.obstacles.regions[:8]] or None)

    def _plan_tick(self) -> None:
        if self.phase is not Phase.FORMATION and not (not self.is_leader and self.phase is Phase.HOVER_START):
            return
        vt = self.link.vehicle_time_unix_s()
        if vt is None:
            return
        t_plan = vt + self.opts.lookahead_s
        if self.is_leader:
            self._leader_tick(vt, t_plan)
        else:
            self._follower_tick(vt, t_plan)

    # leader
    def _leader_tick(self, vt: float, t_plan: float) -> None:
        cur = self._plans[1]
        st, reset = self._plan_start_state(t_plan) if t_plan >= cur.t0_s else (cur.sample(t_plan), False)
        self._timer().take()   # only this step's call is logged with its solve
        out = formation.leader_step(t_plan, st, cur, self._mem, self._step_cfg,
                                    self._timer().wrap(lambda: self.planner.replan(t_plan, st, cur, self.goal)),
                                    # off its plan (a reset, > reset_m): not the plan it flies; the ladder
                                    check_tail=None if reset else lambda tail: self.planner.check(tail, self.goal))
        self._apply_step(out, vt, t_plan, "replan")
        if out.plan is not None:
            # a plan from the measured state (a reset) cannot be spliced onto the flown history: restart it
            # (also when the step flies that plan as a failed solve's fallback or brakes from that state)
            if self._history.follow(t_plan, out.plan, restart=reset and out.action is formation.Action.REPLAN):
                self.events.write("history_restart", t_v=vt, action=out.action.value)
        if out.action is formation.Action.BRAKE_AT_GOAL:
            self._arrived_v = vt
            self.events.write("leader_arrived", t_v=vt)
        elif out.action is formation.Action.AT_GOAL:
            self._check_finish(vt)
        self._send_plan(vt, self._history.composite())

    def _check_finish(self, vt: float, comp: Trajectory | None = None, names=None) -> None:
        """The leader's finish check (every step at the goal): ``finish`` ``reached`` once the formation
        has arrived (``companion.core.arrival.arrival``: the leader within ``goal.radius_m`` of the goal
        by its own state, every follower still predicted within ``goal.follower_tolerance_m`` of its slot
        target on the leader's flown path, from its own state history) continuously for ``goal.settle_s``;
        ``time_limit`` after ``goal.time_limit_s``. Followers that are stopped, stale or lost are not
        waited for. A successor (``comp``: the reference it leads on) takes the slot targets on that
        reference and checks its own position itself (``_check_succession_finish``). Logs ``arrival``
        whenever the answer changes, with the distances."""
        from companion.core.follower import Slot as MpcSlot, slot_target

        if self.finish_reason is not None:
            return
        names = self.followers if names is None else names
        nb = neighbours_from_bus(self.bus, names, self.clock(), self.cfg.timeouts)
        waited = {v.name: (np.asarray(self.bus.last_received(v.name, Kind.STATE).msg.pos_ned_m, float), v.slot)
                  for v in self.sc.followers
                  if v.name in names and nb.uses.get(v.name) is formation.PeerUse.PREDICTED}
        tol = self.sc.goal.follower_tolerance_m
        if comp is None:
            track = list(self._own_track)
            if not track:
                settled, detail = False, {"why": "no state of its own yet"}
            else:
                a = arrival(vt, np.array([x[0] for x in track]), np.array([x[1] for x in track]),
                            self.sc.start_yaw_rad, self.goal, self.sc.goal.radius_m, waited, tol)
                settled = a.all_arrived
                detail = {"leader_goal_distance_m": round(a.leader_goal_distance_m, 3),
                          "slot_error_m": {n: round(e, 3) for n, e in a.slot_error_m.items()}}
        else:
            err = {n: float(np.linalg.norm(pos - slot_target(comp, MpcSlot(s.p_m, s.q_m, s.r_m), vt).pos_ned_m))
                   for n, (pos, s) in waited.items()}
            settled = all(e <= tol for e in err.values())
            detail = {"slot_error_m": {n: round(e, 3) for n, e in err.items()}}
        if settled != getattr(self, "_arrived_last", None):
            self._arrived_last = settled
            self.events.write("arrival", t_v=vt, arrived=settled, **detail)
        if settled:
            self._settled_since = vt if self._settled_since is None else self._settled_since
            if vt - self._settled_since >= self.sc.goal.settle_s:
                self.finish_reason = "reached"
        else:
            self._settled_since = None
        if self.finish_reason is None and vt - self.t_formation0 > self.sc.goal.time_limit_s:
            self.finish_reason = "time_limit"
        if self.finish_reason is not None:
            self.events.write("finish", t_v=vt, reason=self.finish_reason, **detail)

    def _in_vehicle_time(self, boxes):
        """``boxes`` with the moving ones' epoch in vehicle time (``motion_epoch_v``): the MPC samples them
        at its plan's vehicle times."""
        e_v = self.motion_epoch_v()
        return tuple(b.retimed(e_v) if b.moving and e_v is not None else b for b in boxes)

    # follower
    def _recovery_slot(self):
        """This follower's slot as the MPC's ``Slot`` (the formation step's dead-end watch needs it)."""
        from companion.core.follower import Slot as MpcSlot

        slot = self.cfg.slot
        return None if slot is None else MpcSlot(slot.p_m, slot.q_m, slot.r_m)

    def _follower_tick(self, vt: float, t_plan: float) -> None:
        now = self.clock()
        rec = self.bus.last_received(self.leader_name, Kind.PLAN)
        if self.phase is Phase.HOVER_START:
            if rec is None:
                return   # waiting for the leader's initial plan (the supervisor times out)
            self.t_formation0 = rec.msg.trajectory.t0_s
            self.events.write("formation_start", t_v=vt, t0_v=self.t_formation0)
        if not getattr(self, "_mpc_in_vehicle_time", False):   # once, also when rejoining in flight
            self.mpc.obstacles = self._in_vehicle_time(self.mpc.obstacles)
            self._mpc_in_vehicle_time = self.motion_epoch_v() is not None or not any(
                b.moving for b in self.sc.obstacles)
            self._mem = formation.Memory(last_good_t_s=t_plan)
            self._set_phase(Phase.FORMATION)
        views = peer_views_from_bus(self.bus, self.others, now, self.leader_name)
        leader = views[self.leader_name]
        peers = [v for n, v in views.items() if n != self.leader_name]
        st, reset = self._plan_start_state(t_plan)

        def solve(leader_plan, obs, previous):
            return self.mpc.solve(t_plan, st, leader_plan, obs.plans, obs.stopped_ned_m, previous,
                                  regions=obs.boxes)

        def solve_lead(ref, obs, previous):
            return self._leading_mpc().solve(t_plan, st, ref, obs.plans, obs.stopped_ned_m, previous,
                                             regions=obs.boxes)

        timer = self._timer()
        timer.take()   # only this step's call is logged with its solve
        out = formation.follower_step(t_plan, st, self._plans[1], self._mem, self._step_cfg, leader, peers,
                                      timer.wrap(solve), me=self.cfg.name, solve_lead=timer.wrap(solve_lead),
                                      slot=self._recovery_slot(), boxes=self.sc.obstacles)   # dead ends
        self._apply_step(out, vt, t_plan, "mpc" + (" (reset to measured)" if reset else ""), views)
        if out.acting_leader != self.acting_leader and out.acting_leader is not None:
            self.acting_leader = out.acting_leader
            self.events.write("succession", t_v=vt, acting_leader=out.acting_leader)
            log.warning("leader lost: %s leads the formation", out.acting_leader)
        if out.lead_plan is not None:   # this follower leads: the formation follows the lost leader's plan
            self._send_plan(vt, out.lead_plan)
            self._check_succession_finish(vt, out.lead_plan)
        else:
            self._send_plan(vt, self._plans[1])

    def _leading_mpc(self):
        """The MPC a successor flies the lost leader's plan with: its slot is the leader's own place."""
        if self._lead_mpc is None:
            from companion.core.follower import FollowerMPC, Slot as MpcSlot

            self._lead_mpc = FollowerMPC(self.mpc.settings, MpcSlot(0.0, 0.0, 0.0),
                                         self._in_vehicle_time(self.sc.follower_boxes()),
                                         compiled=codecache.loader(self.mpc.settings.compiled))
        return self._lead_mpc

    def _check_succession_finish(self, vt: float, ref: Trajectory) -> None:
        """A successor ends the formation as the leader would: braked at the goal (its reference hovers),
        itself within tolerance of it, the others settled in their slots (``goal.settle_s``)."""
        if self.finish_reason is not None or np.linalg.norm(ref.sample(vt).vel_ned_mps) > 1e-6:
            return
        _, pos, _, _ = self._world_state()
        if pos is None or np.linalg.norm(pos - ref.sample(vt).pos_ned_m) > self.sc.goal.follower_tolerance_m:
            self._settled_since = None
            return
        self._check_finish(vt, ref, [n for n in self.followers if n != self.cfg.name])
