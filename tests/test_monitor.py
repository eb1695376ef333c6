"""swarm-monitor: the pure snapshot and its health rules, the passive bus (joins without a token), and
real demo-peer processes killed / frozen under it; ``--once --json`` as a process.

Zenoh sessions: loopback only, multicast and shm off (``ZenohConfig`` defaults), every one closed."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from companion.onboard.bus import Kind, Received, ZenohBus
from companion.onboard.config import ZenohConfig
from companion.core.elements import Element, Trajectory
from companion.core.follower import slot_positions
from companion.onboard.messages import Failsafe, FlightMode, Phase, PlanMsg, StateMsg, StatusMsg
from companion.ground.monitor import (BusView, Health, Monitor, MonitorSettings, Trails, build_snapshot,
                               render_table)
from companion.core.results import SolveStatus
from companion.scenario import Role
from companion import scenario as scenario_mod
from tests.conftest import ROOT, die_with_parent, free_tcp_port

FLEET = "tmon"


def _state(name, t, pos=(1.0, 2.0, -3.0), role=Role.FOLLOWER):
    return StateMsg(name, t, pos, (1.0, 0.0, 0.0), 0.0, role, FlightMode.OFFBOARD, True, Phase.FORMATION)


def _line_plan(name, t0, seq=0):
    return PlanMsg.from_trajectory(name, t0, seq, Trajectory(t0, (0.0, 0.0, -3.0), 0.0,
                                                             (Element(1.0, 0.0, 0.0, 20.0),)))


def _wait(pred, timeout_s: float, step_s: float = 0.01) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


# ----------------------------------------------------------------------------------------------------
# pure snapshot


def test_snapshot_rows_ages_and_health_rules_are_a_function_of_the_tables_and_now():
    now = 50.0
    latest = {
        ("ok1", Kind.STATE): Received(_state("ok1", 1000.0), 49.9),
        ("ok1", Kind.PLAN): Received(_line_plan("ok1", 999.0), 49.5),
        ("ok1", Kind.STATUS): Received(StatusMsg("ok1", 999.8, Phase.FORMATION, solve_ms=12.5,
                                                 solve_status=SolveStatus.OK, link_age_s=0.05), 49.6),
        ("stale1", Kind.STATE): Received(_state("stale1", 990.0), 48.5),      # 1.5 s old
        ("lost1", Kind.STATE): Received(_state("lost1", 999.0), 49.95),       # fresh but token gone
        ("fs1", Kind.STATE): Received(_state("fs1", 999.0), 49.95),
        ("fs1", Kind.STATUS): Received(StatusMsg("fs1", 999.0, Phase.HOLD, failsafe=Failsafe.LEADER_LOST), 49.9),
        ("bad1", Kind.STATE): Received(_state("bad1", 999.0), 49.95),
        ("bad1", Kind.STATUS): Received(StatusMsg("bad1", 999.0, Phase.FORMATION,
                                                  solve_status=SolveStatus.INFEASIBLE), 49.9),
    }
    view = BusView(frozenset({"ok1", "stale1", "fs1", "bad1", "silent1"}), latest)
    snap = build_snapshot(view, now, MonitorSettings(stale_s=1.0), fleet=FLEET)
    assert [r.name for r in snap.vehicles] == ["bad1", "fs1", "lost1", "ok1", "silent1", "stale1"]
    ok = snap.row("ok1")
    assert ok.health is Health.OK and ok.reasons == ()
    assert ok.state_age_s == pytest.approx(0.1) and ok.plan_age_s == pytest.approx(0.5)
    assert ok.link_age_s == pytest.approx(0.05 + 0.4)  # reported age + age of the status
    assert ok.vehicle_t_s == pytest.approx(1000.1)
    assert ok.pos_cfg_m == (1.0, 2.0, 3.0)  # config frame: altitude up
    assert ok.solve_ms == 12.5 and ok.solve_status == "ok" and ok.failsafe == "none"
    assert ok.role == "follower" and ok.mode == "offboard" and ok.armed is True and ok.phase == "formation"
    # the plan is sampled from the vehicle's current time on: x = 1 m/s * (1000.1 - 999)
    assert len(ok.plan_cfg_m) == 40 and ok.plan_cfg_m[0][0] == pytest.approx(1.1)
    assert snap.row("stale1").health is Health.STALE
    assert snap.row("lost1").health is Health.LOST and snap.row("lost1").pos_cfg_m is not None
    assert snap.row("silent1").health is Health.STALE  # alive, never sent a state
    assert snap.row("fs1").health is Health.WARN and "leader_lost" in snap.row("fs1").reasons[0]
    assert snap.row("bad1").health is Health.WARN and "infeasible" in snap.row("bad1").reasons[0]
    # same inputs, same output; later "now" only ages things
    assert build_snapshot(view, now, MonitorSettings(stale_s=1.0), fleet=FLEET) == snap
    later = build_snapshot(view, now + 1.0, MonitorSettings(stale_s=1.0), fleet=FLEET)
    assert later.row("ok1").health is Health.STALE
    doc = json.loads(json.dumps(snap.to_json()))
    assert doc["counts"] == {"ok": 1, "warn": 2, "stale": 2, "lost": 1}
    render_table(snap)  # renders without error


def test_slot_error_is_the_distance_to_the_slot_target_of_the_live_leader_plan():
    sc = scenario_mod.load("formation_keeping", check_settings=False)
    f = sc.followers[0]
    t0 = 1000.0
    plan = PlanMsg.from_trajectory(sc.leader.name, t0, 1, Trajectory(t0, (0.0, 0.0, -3.0), 0.3,
                                                                    (Element(1.5, 0.0, 0.05, 30.0),)))
    tgt = slot_positions(plan.trajectory, f.slot, [t0 + 5.0])[0]
    off = np.array([0.3, -0.4, 0.0])  # 0.5 m from the target
    latest = {(sc.leader.name, Kind.STATE): Received(_state(sc.leader.name, t0 + 5.0, role=Role.LEADER), 10.0),
              (sc.leader.name, Kind.PLAN): Received(plan, 9.0),
              (f.name, Kind.STATE): Received(_state(f.name, t0 + 5.0, tuple(tgt + off)), 10.0)}
    snap = build_snapshot(BusView(frozenset({sc.leader.name, f.name}), latest), 10.0, scenario=sc)
    assert snap.vehicles[0].name == sc.leader.name  # leader first
    assert snap.row(f.name).slot_error_m == pytest.approx(0.5, abs=1e-9)
    assert snap.row(sc.leader.name).slot_error_m is None
    # leader lost: no slot error (its plan is not trusted)
    snap = build_snapshot(BusView(frozenset({f.name}), latest), 10.0, scenario=sc)
    assert snap.row(f.name).slot_error_m is None


def test_trails_keep_recent_positions_of_live_vehicles_only():
    tr = Trails(max_age_s=1.0, min_step_s=0.2)
    for k in range(20):
        t = 10.0 + 0.1 * k
        latest = {("a", Kind.STATE): Received(_state("a", t, (t, 0.0, -1.0)), t)}
        tr.update(build_snapshot(BusView(frozenset({"a"}), latest), t))
    pts = tr.get("a")
    assert 4 <= len(pts) <= 6  # 1 s at >= 0.2 s spacing
    assert pts[-1][0] == pytest.approx(11.8, abs=0.11) and all(p[2] == 1.0 for p in pts)


# ----------------------------------------------------------------------------------------------------
# the passive bus


def test_the_monitor_joins_without_a_token_and_cannot_publish():
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    with ZenohBus(FLEET, "v1", ZenohConfig(listen=(ep,), lease_ms=500)) as v1:
        mon = Monitor(FLEET, ZenohConfig(listen=("tcp/127.0.0.1:0",), connect=(ep,)))
        with mon:
            assert mon.bus.wait_for(lambda b: "v1" in b.alive_peers(), 5.0)
            assert _wait(lambda: (v1.publish_state(_state("v1", time.time())),
                                  mon.bus.last_received("v1", Kind.STATE))[1] is not None, 5.0)
            time.sleep(0.2)
            assert v1.alive_peers() == frozenset()  # the vehicle sees no new peer
            assert v1.stats.peers_joined == 0
            with pytest.raises(RuntimeError, match="passive"):
                mon.bus.publish_state(_state(mon.bus.vehicle, 1.0))
            snap = mon.tick()
            assert [r.name for r in snap.vehicles] == ["v1"] and snap.vehicles[0].health is Health.OK
        assert not mon.bus.is_open
        assert v1.stats.peers_left == 0


# ----------------------------------------------------------------------------------------------------
# real processes


def _peer(procs, ep: str, name: str, lease_ms: int = 500):
    return procs.start(["-m", "companion.onboard.bus", "peer", "--fleet", FLEET, "--name", name, "--connect", ep,
                        "--listen", "tcp/127.0.0.1:0", "--lease-ms", str(lease_ms), "--rate-hz", "50",
                        "--plan-hz", "5"], name)


@pytest.mark.slow
def test_live_values_then_a_killed_vehicle_is_lost_within_a_second_and_a_frozen_one_stale(procs):
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    # an in-process vehicle is the rendezvous and also publishes status (the demo peers do not)
    with ZenohBus(FLEET, "leader", ZenohConfig(listen=(ep,), lease_ms=500)) as lead, \
            Monitor(FLEET, ZenohConfig(listen=("tcp/127.0.0.1:0",), connect=(ep,)),
                    MonitorSettings(stale_s=1.0)) as mon:
        p_kill = _peer(procs, ep, "p_kill")
        p_freeze = _peer(procs, ep, "p_freeze", lease_ms=10000)  # a long lease: the token outlives the data
        names = {"leader", "p_kill", "p_freeze"}

        def publish_leader():
            t = time.time()
            lead.publish_state(_state("leader", t, (2.0, 0.0, -4.0), Role.LEADER))
            lead.publish_status(StatusMsg("leader", t, Phase.FORMATION, solve_ms=20.0, solve_status=SolveStatus.OK,
                                          link_age_s=0.02, setpoint_rate_hz=50.0))

        def all_live():   # every vehicle healthy, and p_kill's first plan in (it can come after its state)
            publish_leader()
            snap = mon.tick()
            return ({r.name for r in snap.vehicles if r.health is Health.OK} == names
                    and snap.row("p_kill").plan_seq is not None)
        assert _wait(all_live, 15.0, 0.05), mon.tick()
        snap = mon.tick()
        for r in snap.vehicles:
            assert r.alive and r.pos_cfg_m is not None and r.state_age_s < 0.5 and r.mode == "offboard"
        assert snap.row("leader").solve_ms == 20.0 and snap.row("leader").link_age_s < 1.0
        assert snap.row("p_kill").plan_seq is not None and len(snap.row("p_kill").plan_cfg_m) > 0
        x0 = snap.row("p_kill").pos_cfg_m[0]
        assert _wait(lambda: mon.tick().row("p_kill").pos_cfg_m[0] != x0, 2.0)  # live values move

        # killed: its token vanishes with its sockets
        os.killpg(p_kill.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        assert _wait(lambda: (publish_leader(), mon.tick().row("p_kill").health)[1] is Health.LOST, 1.0)
        lost_after = time.monotonic() - t_kill
        # frozen: alive (10 s lease) but silent -> STALE after stale_s
        os.killpg(p_freeze.pid, signal.SIGSTOP)
        try:
            t_freeze = time.monotonic()
            assert _wait(lambda: (publish_leader(), mon.tick().row("p_freeze").health)[1] is Health.STALE, 2.0)
            stale_after = time.monotonic() - t_freeze
            r = mon.tick().row("p_freeze")
            assert r.alive and "state" in r.reasons[0]
            assert mon.tick().row("leader").health is Health.OK
        finally:
            os.killpg(p_freeze.pid, signal.SIGCONT)
    print(f"\nkilled vehicle LOST after {lost_after * 1e3:.0f} ms, frozen one STALE after {stale_after:.2f} s")
    assert 0.9 <= stale_after <= 1.6


def _monitor_cmd(*args):
    return [sys.executable, "-m", "companion.ground.monitor", "--fleet", FLEET, *args]


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT))


@pytest.mark.slow
def test_once_json_prints_one_snapshot_with_the_documented_schema(procs):
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    with ZenohBus(FLEET, "anchor", ZenohConfig(listen=(ep,), lease_ms=500)) as anchor:  # publishes nothing
        _peer(procs, ep, "p1")
        _peer(procs, ep, "p2")
        assert anchor.wait_for(lambda b: {"p1", "p2"} <= b.alive_peers(), 15.0)
        t0 = time.monotonic()
        out = subprocess.run(_monitor_cmd("--connect", ep, "--listen", "tcp/127.0.0.1:0", "--once", "--json",
                                          "--wait-s", "8"),
                             capture_output=True, text=True, timeout=30, cwd=ROOT, env=_env(),
                         preexec_fn=die_with_parent())
        took = time.monotonic() - t0
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["schema"] == 1 and doc["fleet"] == FLEET and doc["stale_s"] == 1.0
    assert doc["monitor_bus"]["dropped_replayed"] == 0 and doc["monitor_bus"]["accepted"] > 0
    assert set(doc["counts"]) == {"ok", "warn", "stale", "lost"}
    by = {v["name"]: v for v in doc["vehicles"]}
    assert {"p1", "p2", "anchor"} <= set(by)  # the anchor is alive without data: STALE
    assert by["anchor"]["health"] == "stale"
    keys = {"name", "health", "reasons", "alive", "role", "mode", "armed", "phase", "state_age_s", "plan_age_s",
            "status_age_s", "link_age_s", "vehicle_t_s", "pos_cfg_m", "vel_cfg_mps", "yaw_deg", "slot_error_m",
            "plan_seq", "plan_cfg_m", "solve_ms", "solve_status", "failsafe", "setpoint_rate_hz", "overruns",
            "detail", "drops"}
    for name in ("p1", "p2"):
        v = by[name]
        assert set(v) == keys
        assert v["health"] == "ok" and v["alive"] is True and v["role"] == "follower" and v["armed"] is True
        assert len(v["pos_cfg_m"]) == 3 and all(math.isfinite(x) for x in v["pos_cfg_m"])
        assert 0 <= v["state_age_s"] < 1.0
    assert took < 5.0  # the silent anchor does not hold it up for the whole --wait-s
    print(f"\n--once --json took {took:.2f} s")


def test_once_exits_non_zero_when_it_cannot_join():
    # client mode with no router: open() fails at once
    out = subprocess.run(_monitor_cmd("--mode", "client", "--connect", f"tcp/127.0.0.1:{free_tcp_port()}",
                                      "--once", "--json"),
                         capture_output=True, text=True, timeout=30, cwd=ROOT, env=_env(),
                         preexec_fn=die_with_parent())
    assert out.returncode == 2 and "cannot join" in out.stderr and out.stdout == ""


def test_each_vehicles_drop_counters_are_shown_in_the_table_and_the_json():
    latest = {
        ("a", Kind.STATE): Received(_state("a", 1000.0), 49.9),
        ("a", Kind.STATUS): Received(StatusMsg("a", 999.9, Phase.FORMATION,
                                               drops={"zenoh_replayed": 4, "zenoh_malformed": 0}), 49.9),
        ("b", Kind.STATE): Received(_state("b", 1000.0), 49.9),
    }
    snap = build_snapshot(BusView(frozenset({"a", "b"}), latest), 50.0, fleet=FLEET)
    a, b = snap.row("a"), snap.row("b")
    assert a.drops == {"zenoh_replayed": 4, "zenoh_malformed": 0} and a.drops_total == 4
    assert b.drops is None and b.drops_total is None   # no status yet: unknown, not zero
    doc = json.loads(json.dumps(snap.to_json()))
    assert {v["name"]: v["drops"] for v in doc["vehicles"]} == {"a": {"zenoh_replayed": 4, "zenoh_malformed": 0},
                                                                 "b": None}
    from rich.console import Console

    con = Console(width=250, record=True)
    con.print(render_table(snap))
    text = con.export_text()
    assert "drops" in text and "a dropped: zenoh replayed 4" in text and "malformed 0" not in text
