"""The companion service as real processes: config errors before anything connects, stale peers not
used (real Zenoh sessions), link loss stops commanding (real sim, SIGSTOP)."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from companion import scenario
from companion.onboard.bus import ZenohBus
from companion.onboard.config import TimeoutsConfig, ZenohConfig, fleet_configs_for_scenario
from companion.core.elements import Trajectory
from companion.onboard.messages import FlightMode, Phase, PlanMsg, StateMsg
from companion.onboard.safety import PeerUse
from companion.scenario import Role
from companion.onboard.service import neighbours_from_bus
from companion.ground.sitl import configure_sim_autopilots
from tests.conftest import ROOT, die_with_parent, free_tcp_port, free_udp_ports

DATA = Path(__file__).parent / "data"


def _fleet(tmp_path: Path, name: str = "sitl_trio", key_dir: Path | None = None) -> tuple[dict, int]:
    sc = scenario.load(DATA / f"{name}.toml")
    ports = free_udp_ports(len(sc.vehicles))
    if key_dir is not None:
        from mavsign import key_path_for, write_key
        key_dir.mkdir(mode=0o700)
        for v in sc.vehicles:
            write_key(key_path_for(key_dir, v.sysid))
    cfgs = fleet_configs_for_scenario(sc, tmp_path / "fleet", port_base=ports[0],
                                      zenoh_endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", run_dir=tmp_path / "logs",
                                      signing_key_dir=key_dir)
    return cfgs, ports[0]


def _run_companion(cfg: Path, log_dir: Path, timeout_s: float = 30.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "companion", "--config", str(cfg), "--log-dir", str(log_dir)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s,
                          preexec_fn=die_with_parent())


@pytest.mark.parametrize("append, key, fix", [
    ("\n[stream]\nrate_hz = 20.0\n", "stream.rate_hz", "stream.rate_hz >= 50"),
    ("\n[timeouts]\nlink_los_s = 3.0\n", "timeouts.link_los_s", "use one of"),
    ("\n[failsafe]\non_leader_lost = \"panic\"\n", "failsafe.on_leader_lost", "hold"),
], ids=["rate-too-low", "typo", "bad-choice"])
def test_bad_config_exits_2_with_file_key_fix_before_anything_connects(tmp_path, append, key, fix):
    cfgs, port_base = _fleet(tmp_path)
    bad = cfgs["f1"]
    bad.write_text(bad.read_text() + append)
    # hold f1's MAVLink port: a companion that got as far as its link would fail on it differently
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", port_base + 1))
    holder.settimeout(0.2)
    try:
        t0 = time.monotonic()
        res = _run_companion(bad, tmp_path / "logs" / "f1")
        assert res.returncode == 2, res.stderr
        assert time.monotonic() - t0 < 20.0
        err = res.stderr
        assert "config error" in err and bad.name in err and key in err and "fix:" in err and fix in err, err
        assert "Traceback" not in err
        assert not (tmp_path / "logs" / "f1" / "f1.jsonl").exists()   # nothing started
        with pytest.raises(socket.timeout):
            holder.recvfrom(100)     # nothing was sent anywhere near the vehicle
    finally:
        holder.close()


def test_missing_config_file_exits_2(tmp_path):
    res = _run_companion(tmp_path / "nope.toml", tmp_path / "logs")
    assert res.returncode == 2 and "nope.toml" in res.stderr and "fix" in res.stderr, res.stderr


def _zcfg(port: int, listen: bool) -> ZenohConfig:
    ep = f"tcp/127.0.0.1:{port}"
    return (ZenohConfig(listen=(ep,), lease_ms=500) if listen
            else ZenohConfig(listen=("tcp/127.0.0.1:0",), connect=(ep,), lease_ms=500))


def _wait(pred, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


@pytest.mark.network
def test_a_peer_whose_data_is_stale_is_a_stopped_obstacle_not_a_plan():
    """Service level: what a follower's MPC receives about a neighbour, from real Zenoh sessions."""
    to = TimeoutsConfig(peer_stale_s=0.4, leader_lost_s=0.5, plan_stale_s=0.6)
    port = free_tcp_port()
    plan = Trajectory.hover(0.0, (5.0, 1.0, -2.5), 0.0, 100.0)
    with ZenohBus("tsvc", "f1", _zcfg(port, True)) as me:
        with ZenohBus("tsvc", "f2", _zcfg(port, False)) as peer:
            assert _wait(lambda: "f2" in me.alive_peers(), 5.0)
            nb = neighbours_from_bus(me, ["f2", "f3"], time.monotonic(), to)
            assert nb.uses == {"f2": PeerUse.UNKNOWN, "f3": PeerUse.UNKNOWN} and not nb.plans and not nb.stopped_ned_m

            def publish(phase=Phase.FORMATION, pos=(5.0, 1.0, -2.5)):
                peer.publish_state(StateMsg("f2", 1.0, pos, (0.0, 0.0, 0.0), 0.0, Role.FOLLOWER,
                                            FlightMode.OFFBOARD, True, phase))
                peer.publish_plan(PlanMsg.from_trajectory("f2", 1.0, 1, plan))

            publish()
            assert _wait(lambda: neighbours_from_bus(me, ["f2"], time.monotonic(), to).plans, 3.0)
            nb = neighbours_from_bus(me, ["f2"], time.monotonic(), to)
            assert nb.uses["f2"] is PeerUse.PREDICTED and len(nb.plans) == 1 and not nb.stopped_ned_m
            # it stops publishing (frozen or dead): after peer_stale_s its plan is never used again; it is
            # where its autopilot may have taken it since (no status: action unknown, a region round its
            # last position growing with its speed limits)
            time.sleep(0.5)
            nb = neighbours_from_bus(me, ["f2"], time.monotonic(), to)
            assert nb.uses["f2"] is PeerUse.STOPPED_OBSTACLE and not nb.plans and not nb.stopped_ned_m
            (box,) = nb.regions
            assert np.all(np.asarray(box.lo_ned_m) < (5.0, 1.0, -2.5)) and np.all((5.0, 1.0, -2.5) < np.asarray(box.hi_ned_m))
            # fresh again, but it says it stopped: an obstacle where it is
            publish(Phase.STOPPED, (6.0, 1.0, -2.5))
            def stopped_at(p):
                st = neighbours_from_bus(me, ["f2"], time.monotonic(), to).stopped_ned_m
                return len(st) == 1 and np.allclose(st[0], p)   # until the new state arrives: its stale region

            assert _wait(lambda: stopped_at((6.0, 1.0, -2.5)), 3.0)
            publish()
            assert _wait(lambda: neighbours_from_bus(me, ["f2"], time.monotonic(), to).plans, 3.0)
        # its session closed (liveliness gone): an obstacle at once, fresh data or not
        assert _wait(lambda: "f2" not in me.alive_peers(), 3.0)
        nb = neighbours_from_bus(me, ["f2"], time.monotonic(), to)
        assert nb.uses["f2"] is PeerUse.STOPPED_OBSTACLE and not nb.plans


def _events(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_link_loss_stops_commanding_and_the_autopilot_failsafe_takes_over(procs, tmp_path):
    sc = scenario.load(DATA / "sitl_solo.toml")
    cfgs, port_base = _fleet(tmp_path, "sitl_solo")
    truth = tmp_path / "truth.json"
    sim = procs.start(["-m", "sim", "--world", str(sc.path), "--port-base", str(port_base), "--truth", str(truth),
                       "--home-delay", "0.5"], "sim")
    configure_sim_autopilots(sc, port_base)     # as a careful operator: COM_OBL_RC_ACT = Hold
    logs = tmp_path / "logs" / "leader"
    comp = procs.start(["-m", "companion", "--config", str(cfgs["leader"]), "--log-dir", str(logs)], "leader")
    jl = logs / "leader.jsonl"
    assert _wait(lambda: any(e["ev"] == "phase" and e["phase"] == "formation" for e in _events(jl)), 60.0), \
        comp.log_path.read_text()[-3000:]
    time.sleep(2.0)   # flying its plan
    os.killpg(sim.pid, signal.SIGSTOP)
    t_stop = time.monotonic()
    try:
        rc = comp.wait(15.0)
        elapsed = time.monotonic() - t_stop
    finally:
        os.killpg(sim.pid, signal.SIGCONT)
    assert rc == 1, comp.log_path.read_text()[-3000:]
    assert 2.5 < elapsed < 3.0 + 4.0, elapsed     # link_loss_s = 3 s (default)
    ev = _events(jl)
    dec = [e for e in ev if e["ev"] == "decision" and e["failsafe"] == "link_lost"]
    assert dec and dec[0]["action"] == "stop_commanding"
    assert next(e for e in ev if e["ev"] == "end")["outcome"] == "link_lost"
    stream = next(e for e in ev if e["ev"] == "stream")
    # the streamer notices the silent link itself or is stopped by the supervisor's link-lost decision a
    # moment earlier (a race with no difference on the wire: either way nothing more is sent)
    assert stream["stop_reason"] in ("link_lost", "stopped")
    # the sim, resumed, sees no more setpoints: its offboard-loss failsafe (COM_OBL_RC_ACT = 5: Hold) flies
    time.sleep(3.0)
    assert procs.stop(sim) == 0
    data = json.loads(truth.read_text())
    veh = data["vehicles_detail"][0]
    assert veh["final_mode"] in ("RTL", "LAND", "LOITER") and veh["final_mode"] != "OFFBOARD", veh
    assert veh["stats"].get("cmd_176_temporarily_rejected", 0) == 0
    assert data["collisions"] == 0


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_mode_taken_by_someone_else_stops_commanding_and_never_fights(procs, tmp_path):
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as mav

    sc = scenario.load(DATA / "sitl_solo.toml")
    cfgs, port_base = _fleet(tmp_path, "sitl_solo")
    truth = tmp_path / "truth.json"
    sim_port = free_udp_ports(1)[0]
    sim = procs.start(["-m", "sim", "--world", str(sc.path), "--port-base", str(port_base), "--truth", str(truth),
                       "--home-delay", "0.5", "--local-port-base", str(sim_port)], "sim")
    configure_sim_autopilots(sc, port_base)
    logs = tmp_path / "logs" / "leader"
    comp = procs.start(["-m", "companion", "--config", str(cfgs["leader"]), "--log-dir", str(logs)], "leader")
    jl = logs / "leader.jsonl"
    assert _wait(lambda: any(e["ev"] == "phase" and e["phase"] == "formation" for e in _events(jl)), 60.0), \
        comp.log_path.read_text()[-3000:]
    time.sleep(1.5)
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sim_port}", source_system=250, source_component=190)
    try:
        gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0)   # AUTO.LOITER
        assert _wait(lambda: any(e["ev"] == "decision" and e["failsafe"] == "autopilot" for e in _events(jl)), 3.0)
    finally:
        gcs.close()
    dec = next(e for e in _events(jl) if e["ev"] == "decision" and e["failsafe"] == "autopilot")
    assert dec["action"] == "stop_commanding"
    time.sleep(2.0)      # it keeps quiet (no new OFFBOARD request) while the pilot holds
    assert comp.poll() is None   # still publishing its state (an obstacle to the others)
    assert procs.stop(comp, signal.SIGTERM) == 1
    ev = _events(jl)
    assert next(e for e in ev if e["ev"] == "end")["outcome"] == "control_taken"
    # the streamer halts itself on the mode change, or the service stops it first (same tick): either way
    assert next(e for e in ev if e["ev"] == "stream")["stop_reason"] in ("control_taken", "stopped")
    assert procs.stop(sim) == 0
    veh = json.loads(truth.read_text())["vehicles_detail"][0]
    assert veh["final_mode"] == "LOITER" and veh["armed"], veh
    # one OFFBOARD from the companion, one LOITER from the "pilot": nothing else was asked
    assert veh["stats"].get("cmd_176_accepted") == 2, veh["stats"]


@pytest.mark.parametrize("url, words", [
    ("udpin:999.1.1.1:14540", "not a valid IPv4 address"),
    ("udpin:127.0.0.1:99999", "not a MAVLink address"),
    ("udpout:no-such-host.invalid:14540", "does not resolve"),
    ("udpin:192.0.2.1:14540", "not an address of this computer"),
], ids=["bad-ip", "bad-port", "unresolvable", "not-local"])
def test_bad_mavlink_host_or_port_exits_2_before_anything_opens(tmp_path, url, words):
    cfgs, port_base = _fleet(tmp_path)
    bad = cfgs["f1"]
    if words == "not an address of this computer":
        # a simulated fleet refuses any non-loopback autopilot first (fault_gate): test the field rule
        fl = bad.parent / "fleet.toml"
        fl.write_text(fl.read_text().replace("simulated = true", "simulated = false"))
    text = bad.read_text()
    good = f"udpin:127.0.0.1:{port_base + 1}"
    assert good in text
    bad.write_text(text.replace(good, url))
    res = _run_companion(bad, tmp_path / "logs" / "f1")
    assert res.returncode == 2, res.stderr
    err = res.stderr
    assert "mavlink.url" in err and bad.name in err and words in err and "fix:" in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "logs" / "f1" / "f1.jsonl").exists()


def test_a_worker_thread_failure_is_a_failsafe_with_its_reason_on_the_bus(tmp_path):
    from companion.onboard.config import load_vehicle_config
    from companion.onboard.messages import Failsafe
    from companion.onboard.service import CompanionService, ServiceOptions

    cfgs, _ = _fleet(tmp_path)
    cfg = load_vehicle_config(cfgs["f1"])

    class Bus:
        statuses = []

        def publish_status(self, st):
            self.statuses.append(st)

    class Link:
        def vehicle_time_unix_s(self):
            return 1_700_000_000.0

    svc = CompanionService(cfg, cfg.load_scenario(), ServiceOptions(log_dir=tmp_path / "logs"))
    svc.bus, svc.link = Bus(), Link()

    def publisher():
        raise ValueError("state: pos_ned_m must be finite")
    svc._start_thread(publisher, "publisher")
    svc._threads[-1].join(2.0)
    fs, why = svc.land_request
    assert fs is Failsafe.THREAD_FAILED and "publisher thread failed" in why and "must be finite" in why
    assert Bus.statuses and Bus.statuses[-1].failsafe is Failsafe.THREAD_FAILED and why in Bus.statuses[-1].detail
    svc.events.close()
    ev = [json.loads(x) for x in (tmp_path / "logs" / "f1.jsonl").read_text().splitlines()]
    assert any(e.get("ev") == "thread_failed" and e.get("thread") == "publisher" for e in ev)


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_spoofed_mavlink_changes_nothing_for_a_signed_companion_process(procs, tmp_path):
    """A stranger on loopback: HEARTBEAT (LOITER), NaN telemetry and a forged clock to the companion's port,
    unsigned and wrongly signed DO_SET_MODE/disarm to the vehicle. The companion keeps control and its
    setpoint destination, its publisher keeps running, and the vehicle obeys only it."""
    from pymavlink.dialects.v20 import common as mav

    from mavsign import enable_signing

    class Sender:
        def __init__(self, port, sysid, compid, key=None):
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.dest = ("127.0.0.1", port)
            self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=compid)
            if key is not None:
                enable_signing(self.mav, key, 0, time.time())

        def write(self, buf):
            self.sock.sendto(buf, self.dest)

    sc = scenario.load(DATA / "sitl_solo.toml")
    keys = tmp_path / "keys"
    cfgs, port_base = _fleet(tmp_path, "sitl_solo", key_dir=keys)
    truth = tmp_path / "truth.json"
    sim_port = free_udp_ports(1)[0]
    sim = procs.start(["-m", "sim", "--world", str(sc.path), "--port-base", str(port_base), "--truth", str(truth),
                       "--home-delay", "0.5", "--local-port-base", str(sim_port), "--signing-key-dir", str(keys)],
                      "sim")
    configure_sim_autopilots(sc, port_base, signing_key_dir=keys)   # signed PARAM_SETs: Hold on offboard loss
    logs = tmp_path / "logs" / "leader"
    comp = procs.start(["-m", "companion", "--config", str(cfgs["leader"]), "--log-dir", str(logs)], "leader")
    jl = logs / "leader.jsonl"
    assert _wait(lambda: any(e["ev"] == "phase" and e["phase"] == "formation" for e in _events(jl)), 90.0), \
        comp.log_path.read_text()[-3000:]
    time.sleep(1.0)
    to_comp = Sender(port_base, 1, 1)                       # claims to be the vehicle
    to_sim = [Sender(sim_port, 250, 190), Sender(sim_port, 250, 190, key=bytes(32 * [3]))]
    t_attack = time.monotonic()
    n_status0 = sum(1 for e in _events(jl) if e["ev"] == "status")
    for k in range(20):
        to_comp.mav.send(to_comp.mav.heartbeat_encode(
            mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
            mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED, (3 << 24) | (4 << 16), 4))
        to_comp.mav.send(to_comp.mav.local_position_ned_encode(10_000 + k, float("nan"), 0, 0, 0, 0, 0))
        to_comp.mav.send(to_comp.mav.system_time_encode(int((time.time() + 62) * 1e6), 10_000 + k))
        for g in to_sim:
            g.mav.send(g.mav.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0))
            g.mav.send(g.mav.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0))
        time.sleep(0.1)
    time.sleep(1.5)
    ev = _events(jl)
    # what an attack could cause: control lost, a dead thread, a landing (a transient MPC tail from a slow
    # solve on a loaded machine is not one: the planner never sees the dropped telemetry)
    bad = [e for e in ev if (e["ev"] == "decision" and e.get("failsafe") not in ("none", "mpc_tail", "mpc_hover"))
           or e["ev"] == "landing"]
    assert not bad, bad
    assert comp.poll() is None, comp.log_path.read_text()[-3000:]
    assert sum(1 for e in ev if e["ev"] == "status") >= n_status0 + 2        # the publisher is alive
    st = [e for e in ev if e["ev"] == "status"][-1]
    assert st["mode"] == "OFFBOARD" and st["armed"] and st["sp_rate_hz"] > 40, st
    assert time.monotonic() - t_attack < 10.0
    assert procs.stop(comp, signal.SIGTERM) == 130
    end = next(e for e in _events(jl) if e["ev"] == "end")
    assert end["mavlink_drops"].get("rx_foreign_endpoint", 0) >= 60, end
    assert procs.stop(sim) == 0
    veh = json.loads(truth.read_text())["vehicles_detail"][0]
    assert veh["stats"].get("dropped_sig_unsigned", 0) >= 40 and veh["stats"].get("dropped_sig_bad_signature", 0) >= 40
    # one OFFBOARD and one HOLD (the SIGTERM exit), both from the companion: the stranger's LOITER never ran
    assert veh["stats"].get("cmd_176_accepted") == 2, veh["stats"]
    assert veh["armed"], veh
