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
from tests.conftest import ROOT, free_tcp_port, free_udp_ports

DATA = Path(__file__).parent / "data"


def _fleet(tmp_path: Path, name: str = "sitl_trio") -> tuple[dict, int]:
    sc = scenario.load(DATA / f"{name}.toml")
    ports = free_udp_ports(len(sc.vehicles))
    cfgs = fleet_configs_for_scenario(sc, tmp_path / "fleet", port_base=ports[0],
                                      zenoh_endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", run_dir=tmp_path / "logs")
    return cfgs, ports[0]


def _run_companion(cfg: Path, log_dir: Path, timeout_s: float = 30.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "companion", "--config", str(cfg), "--log-dir", str(log_dir)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s)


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
            # it stops publishing (frozen or stopped): after peer_stale_s its plan is never used again
            time.sleep(0.5)
            nb = neighbours_from_bus(me, ["f2"], time.monotonic(), to)
            assert nb.uses["f2"] is PeerUse.STOPPED_OBSTACLE and not nb.plans
            assert np.allclose(nb.stopped_ned_m[0], (5.0, 1.0, -2.5))
            # fresh again, but it says it stopped: an obstacle where it is
            publish(Phase.STOPPED, (6.0, 1.0, -2.5))
            assert _wait(lambda: np.allclose(neighbours_from_bus(me, ["f2"], time.monotonic(), to).stopped_ned_m[0],
                                             (6.0, 1.0, -2.5)), 3.0)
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
