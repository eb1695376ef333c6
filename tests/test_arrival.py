"""The formation's arrival (companion.core.arrival): the one definition the leader's finish check and the
flight metrics share, and the leader's finish check that uses it (in-process service, fake bus)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from companion import scenario
from companion.core.arrival import arrival, flown_path
from companion.core.elements import Trajectory
from companion.onboard.bus import Kind
from companion.onboard.messages import FlightMode, Phase, PlanMsg, StateMsg
from companion.scenario import Role, Slot
from tests.servicefakes import FakeBus

DATA = Path(__file__).parent / "data"
GOAL = np.array([20.0, 0.0, -3.0])
SLOTS = {"f1": Slot(2.0, -2.0, 0.0), "f2": Slot(2.0, 2.0, 0.0)}


def _cruise_then_hover(t_arrive_s=20.0, t_end_s=30.0, dt_s=0.05, drift_back_m=0.0, jitter_m=0.0, seed=0):
    """A leader flying north at 1 m/s to GOAL, then hovering there (optionally drifting back, with noise)."""
    t = np.arange(0.0, t_end_s + 1e-9, dt_s)
    x = np.minimum(t, t_arrive_s) - t_arrive_s + GOAL[0]
    hover = t > t_arrive_s
    x[hover] -= drift_back_m * (t[hover] - t_arrive_s) / (t_end_s - t_arrive_s)
    pos = np.stack([x, np.zeros_like(t), np.full_like(t, GOAL[2])], axis=1)
    pos += np.random.default_rng(seed).normal(0.0, jitter_m, pos.shape) if jitter_m else 0.0
    return t, pos


def _targets(t_arrive_s=20.0):
    """Where eq. 6.1 puts the slots behind a leader that flew straight north to GOAL."""
    return {n: GOAL + np.array([-s.p_m, s.q_m, -s.r_m]) for n, s in SLOTS.items()}


def test_a_hover_and_drift_back_at_the_goal_does_not_move_the_slot_targets():
    t, pos = _cruise_then_hover(drift_back_m=0.8, jitter_m=0.01)
    path = flown_path(t, pos, 0.0)
    for name, tgt in _targets().items():
        at_arrival = path.slot_targets(SLOTS[name], 20.0)[0]
        at_end = path.slot_targets(SLOTS[name], 30.0)[0]
        assert np.linalg.norm(at_end - at_arrival) < 0.05, name     # the drift moved nothing
        assert np.linalg.norm(at_end - tgt) < 0.15, name            # nor turned the heading round
    a = arrival(30.0, t, pos, 0.0, GOAL, 0.6, {n: (tgt, SLOTS[n]) for n, tgt in _targets().items()}, 1.0)
    assert a.follower_arrived == {"f1": True, "f2": True} and max(a.slot_error_m.values()) < 0.15
    # the leader itself drifted 0.8 m back: outside its 0.6 m goal radius, so the formation has not arrived
    assert not a.leader_arrived and a.leader_goal_distance_m > 0.6 and not a.all_arrived


def test_a_follower_1_2_m_off_its_slot_target_has_not_arrived():
    t, pos = _cruise_then_hover()
    tg = _targets()
    off = {"f1": (tg["f1"], SLOTS["f1"]), "f2": (tg["f2"] + np.array([0.0, 1.2, 0.0]), SLOTS["f2"])}
    a = arrival(30.0, t, pos, 0.0, GOAL, 0.6, off, 1.0)
    assert a.leader_arrived and a.follower_arrived == {"f1": True, "f2": False}
    assert math.isclose(a.slot_error_m["f2"], 1.2, abs_tol=0.05) and not a.all_arrived
    on = {"f1": off["f1"], "f2": (tg["f2"] + np.array([0.0, 0.9, 0.0]), SLOTS["f2"])}
    assert arrival(30.0, t, pos, 0.0, GOAL, 0.6, on, 1.0).all_arrived


def test_the_leader_outside_its_goal_radius_has_not_arrived_however_settled_its_followers():
    t, pos = _cruise_then_hover()
    pos = pos - np.array([0.645, 0.0, 0.0])          # stopped 0.645 m short of the goal (radius 0.6 m)
    fl = {n: (tgt - np.array([0.645, 0.0, 0.0]), SLOTS[n]) for n, tgt in _targets().items()}
    a = arrival(30.0, t, pos, 0.0, GOAL, 0.6, fl, 1.0)
    assert all(a.follower_arrived.values()) and not a.leader_arrived and not a.all_arrived
    assert math.isclose(a.leader_goal_distance_m, 0.645, abs_tol=1e-6)


# ---------------------------------------------------------------------------------------------------------
# the leader's finish check in the service


def _leader_service(tmp_path):
    from companion.onboard.config import fleet_configs_for_scenario, load_vehicle_config
    from companion.onboard.service import CompanionService, ServiceOptions

    sc = scenario.load(DATA / "sitl_trio.toml")
    cfgs = fleet_configs_for_scenario(sc, tmp_path / "fleet", port_base=40000,
                                      zenoh_endpoint="tcp/127.0.0.1:40001", run_dir=tmp_path / "logs")
    cfg = load_vehicle_config(cfgs["leader"])
    svc = CompanionService(cfg, cfg.load_scenario(), ServiceOptions(log_dir=tmp_path / "logs"))
    svc.bus = FakeBus(clock=svc.clock)
    return svc


def _feed(svc, t0_v: float, vt: float, short_m: float) -> None:
    """The leader's own track: straight along the start heading to ``short_m`` before its goal, then a
    hover; each follower's fresh state exactly at its slot target on that track, with a fresh plan."""
    sc = svc.sc
    goal = np.asarray(sc.goal.pos_ned_m, float)
    h = np.array([math.cos(sc.start_yaw_rad), math.sin(sc.start_yaw_rad), 0.0])
    ts = np.arange(t0_v, vt + 1e-9, 0.1)
    s = np.minimum(ts - t0_v, 8.0) - 8.0 - short_m               # 1 m/s for 8 s, then hovering
    pos = goal + s[:, None] * h
    svc._own_track[:] = [(float(a), b) for a, b in zip(ts, pos)]
    path = flown_path(ts, pos, sc.start_yaw_rad)
    svc.bus.set_alive([v.name for v in sc.vehicles])
    for v in sc.followers:
        tgt = path.slot_targets(v.slot, vt)[0]
        svc.bus.put(v.name, Kind.STATE, StateMsg(v.name, vt, tuple(tgt), (0.0, 0.0, 0.0), sc.start_yaw_rad,
                                                 Role.FOLLOWER, FlightMode.OFFBOARD, True, Phase.FORMATION))
        svc.bus.put(v.name, Kind.PLAN, PlanMsg.from_trajectory(v.name, vt, 1, Trajectory.hover(vt, tgt, 0.0)))


def test_the_leader_does_not_finish_reached_while_itself_outside_its_goal_radius(tmp_path):
    svc = _leader_service(tmp_path)
    t0 = 1_700_000_000.0
    svc.t_formation0 = t0
    radius = svc.sc.goal.radius_m
    settle = svc.sc.goal.settle_s
    # followers settled at their slots for much longer than settle_s, the leader 0.645 m short (radius 0.5)
    for k in range(12):
        vt = t0 + 10.0 + 0.5 * k
        _feed(svc, t0, vt, short_m=radius + 0.145)
        svc._check_finish(vt)
        assert svc.finish_reason is None, k
    # the leader within its radius: reached once everybody has stayed arrived for settle_s
    t_in = t0 + 17.0
    vt = t_in
    while svc.finish_reason is None and vt < t_in + settle + 2.0:
        _feed(svc, t0, vt, short_m=0.2 * radius)
        svc._check_finish(vt)
        vt += 0.5
    assert svc.finish_reason == "reached" and vt - 0.5 - t_in >= settle - 1e-9
    svc.events.close()
    ev = [json.loads(x) for x in (tmp_path / "logs" / "leader.jsonl").read_text().splitlines()]
    arr = [e for e in ev if e.get("ev") == "arrival"]
    assert [e["arrived"] for e in arr] == [False, True]
    assert arr[0]["leader_goal_distance_m"] > radius and arr[1]["leader_goal_distance_m"] <= radius
    fin = next(e for e in ev if e.get("ev") == "finish")
    assert fin["reason"] == "reached" and max(fin["slot_error_m"].values()) < 0.05
