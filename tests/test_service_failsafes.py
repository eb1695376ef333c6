"""Every failsafe through ``CompanionService`` itself, with a fake link and bus (``tests/servicefakes.py``).

The service runs in-process on real threads and clocks (its own planner, publisher and setpoint-stream
threads); only the autopilot and the Zenoh peers are fakes. Each test flies the follower ``f1`` of
``tests/data/sitl_trio.toml``, injects one fault and checks what the service did: the decisions it logged,
the failsafe it published, the commands it sent the autopilot and its outcome.
"""
from __future__ import annotations

import dataclasses
import inspect
import json
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion import scenario
from companion.core.elements import Element, Trajectory
from companion.core.results import SolveStatus
from companion.onboard.bus import Kind, ZenohBus
from companion.onboard.config import (Geofence, OffboardLossAction, StartupConfig, fleet_configs_for_scenario,
                                      load_vehicle_config)
from companion.onboard.mavlink_link import FlightMode as LinkMode, MavlinkLink
from companion.core.lost import LossAction
from companion.onboard.messages import Failsafe, FlightMode, Phase, PlanMsg, StateMsg, StatusMsg
from companion.onboard.service import CompanionService, Outcome, ServiceOptions
from companion.onboard.supervisor import StartupError
from companion.scenario import Role
from tests.servicefakes import PARAMS, FakeBus, FakeLink, FakeMPC

DATA = Path(__file__).parent / "data"


class _Service(CompanionService):
    """The real service with the follower MPC replaced by ``FakeMPC`` (no CasADi build, chosen statuses)."""

    def _build_planner(self) -> None:
        fs = self.cfg.follower_settings(self.sc)
        self.limits = fs.limits
        self.mpc = FakeMPC(fs.limits)
        self.lead_mpc = FakeMPC(fs.limits)

    def _leading_mpc(self):
        return self.lead_mpc


class Harness:
    """f1's service on fakes, with the leader and f2 fed into the bus at 10 Hz until told otherwise."""

    def __init__(self, tmp_path: Path, failsafe: dict | None = None, geofence: Geofence | None = None,
                 f2_alive: bool = True, **opts_kw):
        sc = scenario.load(DATA / "sitl_trio.toml")
        paths = fleet_configs_for_scenario(sc, tmp_path / "fleet", port_base=24540,
                                           zenoh_endpoint="tcp/127.0.0.1:1", run_dir=tmp_path / "logs")
        cfg = load_vehicle_config(paths["f1"])
        # the fake autopilot returns at 5 m on offboard loss (COM_OBL_RC_ACT = 0): clear of this scenario, allowed
        failsafe = {"offboard_loss_actions": (OffboardLossAction.LAND, OffboardLossAction.HOLD,
                                              OffboardLossAction.RETURN), **(failsafe or {})}
        cfg = dataclasses.replace(cfg, failsafe=dataclasses.replace(cfg.failsafe, **failsafe),
                                  limits=dataclasses.replace(cfg.limits, geofence=geofence),
                                  startup=StartupConfig(connect_timeout_s=5.0, autopilot_ready_timeout_s=10.0,
                                                        takeoff_timeout_s=5.0, origin_window_s=0.5))
        self.cfg, self.sc = cfg, sc
        self.link = FakeLink(cfg.home_ned_m, cfg.timeouts.link_loss_s)
        self.bus = FakeBus()
        self.bus.set_alive({"leader", "f2"})
        self.f2_alive = f2_alive
        self.log_dir = tmp_path / "logs" / "f1"
        opts = ServiceOptions(self.log_dir, fleet_timeout_s=5.0, landing_timeout_s=5.0, offboard_after_s=0.3,
                              start_delay_s=0.2, **opts_kw)
        self.svc = _Service(cfg, sc, opts, link_factory=lambda: self.link, bus_factory=lambda: self.bus)
        self.feed_leader = threading.Event()
        self.feed_leader.set()
        self.feed_f2 = threading.Event()
        self.feed_f2.set()
        self._stop = threading.Event()
        self.outcome: Outcome | None = None
        self.error: Exception | None = None
        self.t_end: float | None = None
        vt0 = self.link.vehicle_time_unix_s()
        p0 = sc.hover_start_ned_m("leader")
        self.leader_plan = Trajectory(vt0 + 3.0, p0, sc.start_yaw_rad, [Element(0.5, 0.0, 0.0, 120.0)])
        self.f2_pos = sc.hover_start_ned_m("f2")

    def _feeder(self) -> None:
        seq = 0
        while not self._stop.is_set():
            vt = self.link.vehicle_time_unix_s()
            if self.feed_leader.is_set():
                seq += 1
                st = self.leader_plan.sample(vt)
                self.bus.put("leader", Kind.PLAN, PlanMsg.from_trajectory("leader", vt, seq, self.leader_plan))
                self.bus.put("leader", Kind.STATE, StateMsg("leader", vt, st.pos_ned_m, st.vel_ned_mps, st.yaw_rad,
                                                            Role.LEADER, FlightMode.OFFBOARD, True, Phase.FORMATION))
            if self.feed_f2.is_set():
                f2_plan = Trajectory.hover(vt, self.f2_pos, 0.0, 10.0)
                self.bus.put("f2", Kind.PLAN, PlanMsg.from_trajectory("f2", vt, seq, f2_plan))
                self.bus.put("f2", Kind.STATE, StateMsg("f2", vt, self.f2_pos, (0, 0, 0), 0.0, Role.FOLLOWER,
                                                        FlightMode.OFFBOARD, True, Phase.FORMATION))
                self.bus.put("f2", Kind.STATUS, StatusMsg("f2", vt, Phase.FORMATION, loss_action=LossAction.LAND))
            self._stop.wait(0.1)

    def start(self, until_formation: bool = True) -> "Harness":
        def run():
            try:
                self.outcome = self.svc.run()
            except Exception as exc:          # what the service raised (python -m companion maps it to an exit code)
                self.error = exc
            finally:
                self.t_end = time.monotonic()
        self._threads = [threading.Thread(target=self._feeder, daemon=True), threading.Thread(target=run, daemon=True)]
        for th in self._threads:
            th.start()
        if until_formation:
            assert self.wait(lambda: self.svc.phase is Phase.FORMATION, 15.0), f"never in formation: {self.svc.phase}"
        return self

    def stop(self) -> None:
        self.svc.request_stop()
        self._stop.set()
        for th in self._threads:
            th.join(10.0)

    def finish(self, timeout_s: float = 20.0) -> Outcome:
        self._threads[1].join(timeout_s)
        assert not self._threads[1].is_alive(), f"the service did not end (phase {self.svc.phase})"
        self._stop.set()
        return self.outcome

    @staticmethod
    def wait(pred, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def events(self, ev: str | None = None) -> list[dict]:
        path = self.log_dir / "f1.jsonl"
        out = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
        return [e for e in out if ev is None or e["ev"] == ev]

    def decisions(self) -> list[tuple[str, str]]:
        return [(e["action"], e["failsafe"]) for e in self.events("decision")]

    def published_failsafes(self) -> list[Failsafe]:
        out = []
        for m in self.bus.mine(Kind.STATUS):
            if not out or out[-1] is not m.failsafe:
                out.append(m.failsafe)
        return out


@pytest.fixture
def harness(tmp_path):
    made = []

    def make(**kw) -> Harness:
        h = Harness(tmp_path, **kw)
        made.append(h)
        return h
    yield make
    for h in made:
        h.stop()


def test_a_silent_peer_is_avoided_where_its_autopilot_will_take_it_and_each_vehicle_publishes_its_own(harness):
    from companion.core.follower import FollowerMPC

    assert list(inspect.signature(FakeMPC.solve).parameters) == list(inspect.signature(FollowerMPC.solve).parameters)
    h = harness().start()
    assert h.wait(lambda: len(h.svc.mpc.calls) >= 2, 5.0)
    def lost(boxes):   # the lost regions among the MPC's boxes (the others are downwash columns)
        return [b for b in boxes if not b.name.startswith("downwash")]

    assert not any(lost(r) for r in h.svc.mpc.regions)
    assert any(h.svc.mpc.regions)              # every other vehicle's downwash columns
    # f1 publishes what its autopilot does on loss (the fake's COM_OBL_RC_ACT = 0: return at 5 m)
    st = h.bus.mine(Kind.STATUS)[-1]
    assert st.loss_action is LossAction.RETURN and st.return_alt_m == 5.0
    assert st.loss_after_s == PARAMS["COM_OF_LOSS_T"]   # when its autopilot's failsafe engages
    assert st.home_ned_m == pytest.approx(tuple(h.cfg.home_ned_m))
    h.feed_f2.clear()                          # f2's companion dies: nothing more, liveliness gone
    h.bus.set_alive({"leader"})
    n = len(h.svc.mpc.calls)
    assert h.wait(lambda: len(h.svc.mpc.calls) >= n + 2, 5.0)
    regions = lost(h.svc.mpc.regions[-1])
    assert regions, h.svc.mpc.calls[-3:]
    (box,) = regions                           # f2 said its autopilot lands: a column down to the ground
    assert box.hi_ned_m[2] == pytest.approx(-h.sc.ground_alt_m)
    assert box.lo_ned_m[0] < h.f2_pos[0] < box.hi_ned_m[0] and box.lo_ned_m[1] < h.f2_pos[1] < box.hi_ned_m[1]
    assert h.svc.mpc.calls[-1][2] == 0         # not a stopped point any more


def test_fakes_match_the_real_classes():
    """The fakes offer only what the real link and bus offer, with the same parameters."""
    for fake, real in ((FakeLink, MavlinkLink), (FakeBus, ZenohBus)):
        init_src = inspect.getsource(real.__init__)
        for name, member in vars(fake).items():
            if name.startswith("_") and name not in ("__enter__", "__exit__"):
                continue
            if name in ("silence", "take_mode", "move_to_world", "sent", "put", "set_alive", "mine"):
                continue   # the test's side
            assert hasattr(real, name), f"{fake.__name__}.{name} does not exist on {real.__name__}"
            if callable(member):
                fp = list(inspect.signature(member).parameters)
                rp = list(inspect.signature(getattr(real, name)).parameters)
                assert fp == rp, f"{fake.__name__}.{name}{fp} differs from {real.__name__}.{name}{rp}"
        for attr in ("healthy", "vehicle_clock", "target_system", "clock"):
            if fake is FakeLink:
                assert f"self.{attr}" in init_src or hasattr(real, attr), attr


@pytest.mark.parametrize("wait_s", [3.0, 0.0])
def test_a_starved_setpoint_stream_gets_time_before_offboard_and_only_then_start_up_gives_up(harness, wait_s,
                                                                                            caplog):
    """The stream has not yet run 1 s at the offboard rate when OFFBOARD is due (a starved computer): the
    service waits up to ``offboard_stream_wait_s`` for it and flies; with no wait it refuses and lands."""
    h = harness(offboard_stream_wait_s=wait_s)
    h.link.stream_ok_from_s = math.inf                   # starved until released below
    h.start(until_formation=False)
    assert h.wait(lambda: h.link.setpoints >= 10, 15.0)
    time.sleep(1.0)                                      # past offboard_after_s (0.3 s): still starved
    h.link.stream_ok_from_s = h.link.clock()
    if wait_s > 0:
        assert h.wait(lambda: h.svc.phase is Phase.FORMATION, 15.0), h.svc.phase
        waits = h.events("offboard_stream_wait")
        assert waits and waits[0]["ok"] and waits[0]["waited_s"] > 0.5, waits
        assert h.link.sent("offboard")
    else:
        assert h.finish() is None                         # no outcome: start-up failed ...
        assert isinstance(h.error, StartupError) and "offboard refused" in str(h.error), h.error
        assert not h.link.sent("offboard") and h.link.sent("land")   # ... after take-off: it landed
        assert any(e["reason"].startswith("offboard refused") for e in h.events("startup_abort"))


def test_mpc_failure_ladder_flies_the_tail_then_hovers_then_lands(harness):
    h = harness(failsafe=dict(mpc_tail_max_s=1.0, mpc_hover_s=1.5)).start()
    assert h.wait(lambda: len(h.svc.mpc.calls) >= 3, 5.0)
    # every vehicle is an obstacle: f1's MPC got the leader and f2 as predicted neighbours
    assert all(n_pred == 2 and n_stopped == 0 for _, n_pred, n_stopped in h.svc.mpc.calls[1:3]), h.svc.mpc.calls
    h.svc.mpc.status = SolveStatus.FALLBACK
    t_fail = time.monotonic()
    assert h.finish() is Outcome.LANDED_FAILSAFE
    dec = h.decisions()
    order = [fs for _, fs in dec]
    assert order.index("mpc_tail") < order.index("mpc_hover") < order.index("mpc_land"), dec
    assert ("hover", "mpc_hover") in dec and ("land", "mpc_land") in dec
    # the hover was a new, stopped plan; then HOLD and LAND were sent, about tail + hover after the failures
    plans = h.events("plan")
    assert any("hover" in p["why"] for p in plans)
    land_s = h.link.sent("land")[0] - t_fail
    assert 1.0 + 1.5 - 0.1 < land_s < 1.0 + 1.5 + 2.5, land_s
    assert h.link.sent("hold")
    assert Failsafe.MPC_TAIL in h.published_failsafes() and Failsafe.MPC_HOVER in h.published_failsafes()
    assert h.events("end")[0]["failsafe"] == "mpc_land"


def test_leader_lost_hovers_in_place_then_lands(harness):
    h = harness(failsafe=dict(leader_lost_land_after_s=1.5)).start()
    assert h.wait(lambda: len(h.svc.mpc.calls) >= 2, 5.0)
    n_solves = len(h.svc.mpc.calls)
    h.feed_leader.clear()
    h.bus.set_alive({"f2"})          # its liveliness token goes too
    t_lost = time.monotonic()
    assert h.finish() is Outcome.LANDED_FAILSAFE
    dec = h.decisions()
    assert ("hover", "leader_lost") in dec and ("land", "leader_lost") in dec, dec
    assert len(h.svc.mpc.calls) <= n_solves + 1   # no solving without a leader
    land_s = h.link.sent("land")[0] - t_lost
    assert 1.5 < land_s < 1.5 + 1.5 + 2.0, land_s   # hover leader_lost_land_after_s, then land
    assert Failsafe.LEADER_LOST in h.published_failsafes()
    hover = [p for p in h.events("plan") if "leader lost" in p["why"]]
    assert len(hover) == 1   # one stop-and-hover, kept


def test_geofence_holds_then_lands_after_its_own_delay_as_its_own_failsafe(harness, tmp_path):
    sc = scenario.load(DATA / "sitl_trio.toml")
    p = sc.hover_start_ned_m("f1")
    fence = Geofence(tuple(p - 5.0), tuple(p + 5.0))
    # leader_lost_land_after_s is deliberately different: the geofence must use its own delay
    h = harness(failsafe=dict(geofence_land_after_s=1.0, leader_lost_land_after_s=8.0), geofence=fence).start()
    time.sleep(0.5)
    assert not h.link.sent("hold")
    h.link.move_to_world(p + np.array([6.0, 0.0, 0.0]))   # blown outside the fence
    t_out = time.monotonic()
    assert h.finish() is Outcome.LANDED_FAILSAFE
    assert ("hold", "geofence") in h.decisions(), h.decisions()
    hold_s, land_s = h.link.sent("hold")[0] - t_out, h.link.sent("land")[0] - t_out
    assert hold_s < 0.5, hold_s
    assert 1.0 - 0.1 < land_s - hold_s < 1.0 + 0.8, (hold_s, land_s)   # not the old fixed 3 s
    assert Failsafe.GEOFENCE in h.published_failsafes()
    assert Phase.HOLD in [m.phase for m in h.bus.mine(Kind.STATUS)] or \
        any(e["phase"] == "hold" for e in h.events("phase"))
    assert h.events("end")[0]["failsafe"] == "geofence"


def test_mode_taken_by_someone_else_stops_commanding_and_never_fights(harness):
    h = harness().start()
    time.sleep(0.3)
    n_cmd = len(h.link.commands)
    h.link.take_mode(LinkMode.POSCTL)
    t_taken = time.monotonic()
    assert h.wait(lambda: h.svc.phase is Phase.STOPPED, 2.0)
    sp_after = h.link.setpoints
    time.sleep(0.5)
    assert h.link.setpoints - sp_after <= 1, "setpoints went on after the mode was taken"
    assert len(h.link.commands) == n_cmd, h.link.commands[n_cmd:]   # no HOLD, LAND or OFFBOARD: never fights
    assert ("stop_commanding", "autopilot") in h.decisions()
    assert h.svc.bus.mine(Kind.STATE)[-1].t_s > h.link.vehicle_time_unix_s(t_taken)   # still an obstacle
    h.link.armed = False                                   # the pilot lands and disarms
    assert h.finish() is Outcome.CONTROL_TAKEN


def test_link_loss_stops_commanding_and_leaves_the_vehicle_to_its_autopilot(harness):
    h = harness().start()
    time.sleep(0.3)
    n_cmd = len(h.link.commands)
    h.link.silence()
    t_silent = time.monotonic()
    assert h.finish() is Outcome.LINK_LOST
    assert h.t_end - t_silent > h.cfg.timeouts.link_loss_s
    assert h.t_end - t_silent < h.cfg.timeouts.link_loss_s + 2.0
    assert len(h.link.commands) == n_cmd
    assert h.link.last_setpoint_s - t_silent < h.cfg.timeouts.link_loss_s + 0.1
    assert ("stop_commanding", "link_lost") in h.decisions()
    assert h.events("end")[0]["outcome"] == "link_lost"


@pytest.mark.parametrize("order, f2_alive", [(("f1", "f2"), True), (("f2", "f1"), False)],
                         ids=["f1-first", "f2-first-but-dead"])
def test_leader_loss_with_succession_f1_leads_on_the_leaders_last_plan(harness, order, f2_alive):
    from companion.onboard.config import LeaderLostAction

    h = harness(failsafe=dict(on_leader_lost=LeaderLostAction.SUCCEED, succession=order)).start()
    assert h.wait(lambda: len(h.svc.mpc.calls) >= 2, 5.0)
    if not f2_alive:
        h.feed_f2.clear()
    h.feed_leader.clear()
    h.bus.set_alive({"f2"} if f2_alive else set())
    t_lost = time.monotonic()
    assert h.wait(lambda: h.svc.acting_leader == "f1", 5.0), h.decisions()
    took_s = time.monotonic() - t_lost
    assert took_s < h.cfg.timeouts.leader_lost_s + 2 * h.svc.period_s + 0.3, took_s   # bounded
    assert h.wait(lambda: len(h.svc.lead_mpc.calls) >= 3, 5.0)
    # f1 publishes the lost leader's plan as the formation's leader plan, flies it with its leading MPC
    last_leader = h.bus.last_received("leader", Kind.PLAN).msg.trajectory
    mine = h.bus.mine(Kind.PLAN)[-1].trajectory
    t = h.link.vehicle_time_unix_s() + 1.0
    assert np.allclose(mine.sample(t).pos_ned_m, last_leader.sample(t).pos_ned_m)
    assert ("fly", "leader_lost") in h.decisions()
    assert h.svc.land_request is None and not h.link.sent("land")   # no landing: it leads
    assert any(e["acting_leader"] == "f1" for e in h.events("succession"))
    _, n_pred, _ = h.svc.lead_mpc.calls[-1]
    assert h.svc.lead_mpc.regions[-1], "the lost leader is still avoided"


@pytest.mark.parametrize("value, problem", [('["f1", "leader"]', "['leader'] are not followers"),
                                            ('["f1", "f1"]', "expected a list of distinct vehicle names"),
                                            ('"f1"', "expected a list of distinct vehicle names")])
def test_succession_config_is_validated_naming_file_key_and_fix(tmp_path, value, problem):
    from companion.onboard.config import ConfigError

    sc = scenario.load(DATA / "sitl_trio.toml")
    paths = fleet_configs_for_scenario(sc, tmp_path / "fleet", zenoh_endpoint="tcp/127.0.0.1:1")
    f1 = paths["f1"]
    f1.write_text(f1.read_text() + f'\n[failsafe]\non_leader_lost = "succeed"\nsuccession = {value}\n')
    with pytest.raises(ConfigError) as ei:
        load_vehicle_config(f1)
    msg = str(ei.value)
    assert str(f1.name) in msg and "failsafe.succession" in msg and problem in msg and "fix:" in msg, msg
    f1.write_text(f1.read_text().replace(f"succession = {value}", 'succession = ["f2", "f1"]'))
    assert load_vehicle_config(f1).failsafe.succession == ("f2", "f1")


def test_a_long_solve_never_silences_the_plan_being_flown_until_that_plan_runs_out(harness):
    """A solve that runs long (a starved machine) must not make the others take this vehicle for a lost
    one: its plan keeper re-sends the plan it flies every ``plan_heartbeat_s``, the same plan under the
    same number, until that plan runs out; the planner's next plan then goes out as usual."""
    h = harness().start()
    assert h.wait(lambda: len(h.svc.mpc.calls) >= 2, 5.0)
    real, stalled = h.svc.mpc.solve, []

    def slow_once(*a, **kw):
        if not stalled:
            stalled.append(time.monotonic())
            time.sleep(4.5)
        return real(*a, **kw)

    h.svc.mpc.solve = slow_once
    assert h.wait(lambda: len(stalled) == 1, 3.0)
    t0 = stalled[0]
    assert h.wait(lambda: time.monotonic() > t0 + 5.0, 7.0)
    every_s = h.cfg.timeouts.plan_heartbeat_s
    plans = [(t, m) for t, k, m in h.bus.published if k is Kind.PLAN]
    before = [m for t, m in plans if t < t0][-1]
    during = [(t, m) for t, m in plans if t0 <= t < t0 + 4.5]
    assert during and all(m.seq == before.seq and m.t_s == before.t_s for _, m in during)   # the same plan
    epoch = h.link.vehicle_time_unix_s() - time.monotonic()
    runs_out = before.trajectory.t_end_s - epoch                    # local time the plan ends
    assert t0 + 1.5 < runs_out < t0 + 4.0, (runs_out - t0)
    times = [t0] + [t for t, _ in during if t < runs_out]
    assert len(times) >= 3 and max(np.diff(times)) < every_s + 0.4, np.diff(times)   # never silent for long
    assert not [t for t, _ in during if t > runs_out + 0.05]        # a plan that ran out is not re-sent
    after = [m for t, m in plans if t >= t0 + 4.5]
    assert after and after[-1].seq > before.seq                     # the planner publishes again
    rep = h.events("plan_republished")
    assert [e for e in rep if e["seq"] == before.seq]               # logged once for the plan it re-sent
