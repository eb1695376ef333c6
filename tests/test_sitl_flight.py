"""End-to-end SITL flights: the simulator plus one ``python -m companion`` process per vehicle over real
UDP MAVLink and real Zenoh on loopback (``companion.ground.sitl.run`` starts and always stops them all).

Bounds (documented here and in tests/data/sitl_trio.toml): 0 ground-truth contacts over the whole run,
formation error RMS <= 0.3 m and max <= 1.0 m over the cruise, every 1-second setpoint window >= 50 sends, no gap >= 250 ms
while streaming, OFFBOARD requested only after >= 1 s of stream and never rejected.
"""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from companion.ground import report
from companion import scenario
from companion.ground import sitl
from companion.ground.fastloop import LoopOutcome

DATA = Path(__file__).parent / "data"


def _fly(path: Path, out: Path, progress=None):
    sc = scenario.load(path)
    run = sitl.run(sc, out, sitl.SitlSettings(), progress=progress)
    m = sitl.sitl_metrics(run, report.compute_metrics(run.record))
    report.write_metrics(m, out / "metrics.json")
    return sc, run, m


def _low_priority():
    """preexec_fn of the observers and attackers started during a flight: their start-up (imports) must
    not take CPU from the companions' setpoint streams on a 2-core machine."""
    import os

    os.nice(19)


def _stream_before_offboard(run):
    for name, ev in run.events.items():
        started = next(e for e in ev if e["ev"] == "stream_started")
        asked = next(e for e in ev if e["ev"] == "offboard_requested")
        engaged = next(e for e in ev if e["ev"] == "offboard")
        assert started["t_mono"] + 1.0 <= asked["t_mono"] <= engaged["t_mono"], name
        assert asked["sent"] >= 45, (name, asked)
    for d in run.truth["vehicles_detail"]:
        st = d["stats"]
        assert st.get("cmd_176_temporarily_rejected", 0) == 0, (d["name"], st)
        assert st.get("cmd_176_accepted", 0) >= 1, (d["name"], st)
        assert not d["armed"], d     # landed and disarmed


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_leader_and_two_followers_fly_the_formation_end_to_end(tmp_path, record_property):
    """Also: the default fleet is the secure one (mutual TLS, access control), the monitor command
    printed for the run, with its read-only certificate, sees every vehicle in flight, and attacks during
    the flight change nothing: a stranger over plain TCP, and a session holding f1's own certificate
    that forges the leader's landing state, plan, status and liveliness token for 6 s."""
    import json
    import os
    import shlex
    import subprocess
    import sys

    monitor: list[subprocess.Popen] = []
    snaps: list[dict] = []
    attackers: list[subprocess.Popen] = []
    env = dict(os.environ, PYTHONPATH=str(DATA.parent.parent))

    def has_statuses(snap: dict) -> bool:
        return bool(snap.get("vehicles")) and all(v["drops"] is not None for v in snap["vehicles"])

    def progress(p):
        if p.flight_t_s is None or p.flight_t_s < 3.0:
            return
        args = shlex.split(p.monitor_cmd)[1:] + ["--once", "--json", "--wait-s", "8"]
        if monitor and monitor[-1].poll() is not None and len(snaps) < len(monitor):
            out, _ = monitor[-1].communicate()
            snaps.append(json.loads(out) if monitor[-1].returncode == 0 else {})
        # under load a snapshot may miss the 2 Hz statuses: look again (at most 4 times)
        if (not monitor or (len(snaps) == len(monitor) and not has_statuses(snaps[-1]))) and len(monitor) < 4:
            monitor.append(subprocess.Popen([sys.executable, "-m", "companion.ground.monitor", *args],
                                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env))
        if not attackers:
            ep = args[args.index("--connect") + 1]
            fleet, certs = args[args.index("--fleet") + 1], tmp_path / "certs"
            attack = [sys.executable, "-m", "companion.ground.attacks", "--fleet", fleet, "--target", "leader",
                      "--duration", "6"]
            attackers.append(subprocess.Popen(attack + ["--connect", "tcp/" + ep.split("/", 1)[1], "--own", "rogue"],
                                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                                              preexec_fn=_low_priority))
            attackers.append(subprocess.Popen(attack + ["--connect", ep, "--tls", str(certs / "ca.pem"),
                                                        str(certs / "f1.pem"), str(certs / "f1.key")],
                                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                                              preexec_fn=_low_priority))

    try:
        sc, run, m = _fly(DATA / "sitl_trio.toml", tmp_path, progress)
        if len(snaps) < len(monitor):
            out, err = monitor[-1].communicate(timeout=60)
            snaps.append(json.loads(out) if monitor[-1].returncode == 0 else {})
        seen = [json.loads(a.communicate(timeout=60)[0].strip().splitlines()[-1]) for a in attackers]
    finally:
        for p in monitor + attackers:
            if p.poll() is None:
                p.kill()
                p.wait(5)
    assert seen[0] == {"seen": [], "tokens": []}, seen[0]          # the stranger never linked
    assert "formation/sitl_sitl_trio/f2/alive" in seen[1]["tokens"]   # the f1-certificate forger did
    assert snaps and all(sn for sn in snaps), [m_.stderr.read() for m_ in monitor if m_.stderr]
    snap = next((sn for sn in snaps if has_statuses(sn)), snaps[-1])
    assert {v["name"] for v in snap["vehicles"]} == {"leader", "f1", "f2"}
    assert all(v["alive"] for v in snap["vehicles"]), snap["vehicles"]
    drops = {v["name"]: v["drops"] for v in snap["vehicles"] if v["drops"] is not None}  # from statuses (1-2 Hz)
    print("drops seen by the monitor:", drops)
    # nothing dropped but the telemetry that reaches a companion before the autopilot's first heartbeat (the
    # simulated autopilots are configured, and stream, before the companions bind: up to a second of it)
    assert drops and all(sum(v for k, v in d.items() if k != "rx_before_heartbeat") == 0 for d in drops.values()), drops
    assert all(d.get("rx_before_heartbeat", 0) < 300 for d in drops.values()), drops
    # every status is the genuine one (a forged status carries no counters), also the leader's under attack
    assert all(set(d) >= {"zenoh_malformed", "zenoh_replayed", "zenoh_future"} for d in drops.values()), drops
    # the first snapshot with statuses: in formation flight, or already landing when the monitor was slow
    assert {v["name"]: v["phase"] for v in snap["vehicles"]}["leader"] in ("formation", "landing")
    fleet = (tmp_path / "fleet" / "fleet.toml").read_text()
    assert "access_control = true" in fleet and "tls_ca" in fleet
    assert 'listen = ["tls/127.0.0.1:' in (tmp_path / "fleet" / "leader.toml").read_text()
    assert "--tls-cert" in (tmp_path / "monitor.txt").read_text()
    record_property("metrics", {k: m[k] for k in ("formation_error_rms_m", "formation_error_max_m",
                                                  "min_separation_m", "setpoint_rate_min_hz",
                                                  "setpoint_jitter_p99_ms_max", "solve_ms_by_role")})
    print({k: m[k] for k in ("formation_error_rms_m", "formation_error_max_m", "min_separation_m",
                             "setpoint_rate_min_hz", "setpoint_jitter_p99_ms_max", "solve_ms_by_role")})
    assert run.exit_codes == {"leader": 0, "f1": 0, "f2": 0}, run.exit_codes
    assert run.record.outcome is LoopOutcome.REACHED
    assert m["collisions"] == [] and run.truth["collisions"] == 0
    assert m["min_separation_m"] > 0.25 and m["min_obstacle_clearance_m"] > 0.6
    assert m["all_reached_goal"], m["reached_goal"]
    assert m["formation_error_rms_m"] <= 0.3 and m["formation_error_max_m"] <= 1.0
    # every trailing 1 s window of sends holds >= 50 setpoints (the companions stream at 60 Hz on deadlines
    # so that a loaded machine stays above the requirement), and no gap comes near COM_OF_LOSS_T (1 s)
    assert m["setpoint_rate_min_hz"] >= 50.0
    assert max(p["max_gap_ms"] for p in m["setpoint_by_vehicle"].values()) < 250.0
    assert all(math.isfinite(p["jitter_p99_ms"]) for p in m["setpoint_by_vehicle"].values())
    _stream_before_offboard(run)
    assert report.check_expectations(run.record, m, sc.formation_radius_m) == []
    # flown with MAVLink 2 signing (the default): nothing genuine was ever dropped as unsigned or forged
    assert sorted(p.name for p in (tmp_path / "keys").iterdir()) == ["1.key", "2.key", "3.key"]
    for d in run.truth["vehicles_detail"]:
        assert not {k: v for k, v in d["stats"].items() if k.startswith("dropped_sig")}, d["stats"]


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_follower_failure_the_stopped_vehicle_is_passed_without_contact(tmp_path):
    sc, run, m = _fly(scenario.resolve("follower_failure"), tmp_path)
    print({k: m[k] for k in ("formation_error_rms_m", "formation_error_max_m", "min_separation_m",
                             "min_separation_pair", "setpoint_rate_min_hz", "stopped", "reached_goal")})
    assert run.exit_codes == {"leader": 0, "f1": 0, "f2": 0, "f3": 0}, run.exit_codes
    assert set(m["stopped"]) == {"f2"} and m["stopped"]["f2"] == pytest.approx(6.0, abs=0.6)
    f2 = next(e for e in run.events["f2"] if e["ev"] == "silent")   # stopped publishing, at rest
    assert f2["pos"] is not None
    assert m["collisions"] == [], m["collisions"]
    assert run.truth["collisions"] == 0, run.truth["collisions"]
    assert m["all_reached_goal"], m["reached_goal"]
    assert run.record.outcome is LoopOutcome.REACHED
    _stream_before_offboard(run)
    # the passing f1 keeps r_a (surface to surface) from the stopped f2 in the simulator's ground truth,
    # tracking error included (README "Clearance under load": f2's Hold brakes to a stop point ahead and
    # f1 models it there; clearance_runs at 2 busy loops: 0.28-1.18 m)
    gap = report.follower_surface_gap_m(sc, m)
    assert gap is not None and gap >= sc.follower_settings().r_a_m, (gap, m["min_separation_pair"])


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_leader_companion_killed_the_first_follower_leads_the_formation_to_the_goal(tmp_path):
    """Leader loss with succession end to end: the leader's companion is killed (SIGKILL) mid-flight; its
    autopilot flies its offboard-loss failsafe (Land, as the SITL runner configures it); f1, first in the
    configured order, takes over the leader's last plan and leads f2 to the goal; nobody touches anybody."""
    sc = scenario.load(DATA / "sitl_trio.toml")
    kill_s = 4.0
    settings = sitl.SitlSettings(
        vehicle_config_append='[failsafe]\non_leader_lost = "succeed"\nsuccession = ["f1", "f2"]',
        kill_at_flight_s=(("leader", kill_s),))
    run = sitl.run(sc, tmp_path, settings)
    assert run.exit_codes["f1"] == 0 and run.exit_codes["f2"] == 0, run.exit_codes
    succ = [e for e in run.events["f1"] if e["ev"] == "succession"]
    assert succ and succ[0]["acting_leader"] == "f1", [e["ev"] for e in run.events["f1"]][-30:]
    t0 = next(e["t0_v"] for e in run.events["f1"] if e["ev"] == "formation_start")
    took_s = succ[0]["t_v"] - t0 - kill_s
    assert took_s <= 1.5 + 2 * sc.follower_period_s + 1.0, took_s   # leader_lost_s + two periods (+ kill latency)
    f2_succ = [e for e in run.events["f2"] if e["ev"] == "succession"]
    assert f2_succ and f2_succ[0]["acting_leader"] == "f1"
    assert run.truth["collisions"] == 0, run.truth["contacts"]
    # f1 ended the formation as the leader would (a normal landing), hovering in the goal zone (plus its
    # tracking tolerance): it got past the dead leader's region once that vehicle must have landed
    landing = next(e for e in run.events["f1"] if e["ev"] == "landing")
    assert landing["normal"], landing
    hover = [e for e in run.events["f1"] if e["ev"] == "status" and e["t_v"] <= landing["t_v"] and e.get("pos")][-1]
    goal = sc.goal.pos_ned_m
    assert math.dist(hover["pos"], goal) <= sc.goal.radius_m + sc.goal.follower_tolerance_m, hover["pos"]
    # ... and landed clear of where the dead leader may have landed (its region's footprint), as did f2
    names = [v["name"] for v in run.truth["vehicles"]]
    end = {n: run.truth["track"][-1][1 + 3 * k: 4 + 3 * k] for k, n in enumerate(names)}
    gap = min(math.dist(end["leader"][:2], end[n][:2]) - sc.vehicle("leader").radius_m - sc.vehicle(n).radius_m
              for n in ("f1", "f2"))
    assert gap >= sc.landing_clearance_m, (end, gap)
