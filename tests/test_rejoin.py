"""Rejoin, never take over (real processes: the simulator and ``python -m companion`` over UDP MAVLink and
Zenoh). A companion killed in flight and restarted while its vehicle flies the autopilot's failsafe must
never arm, take off or ask for offboard by itself; it publishes the vehicle's real state and waits."""
from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from companion import scenario
from companion.onboard.bus import Kind, ZenohBus
from companion.onboard.config import ZenohConfig, fleet_configs_for_scenario, load_vehicle_config
from companion.onboard.messages import Phase
from companion.ground.sitl import configure_sim_autopilots
from tests.conftest import free_tcp_port, free_udp_ports

DATA = Path(__file__).parent / "data"


def _events(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def _wait(pred, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def _commands(stats: dict, cmd: int) -> int:
    return sum(v for k, v in stats.items() if k.startswith(f"cmd_{cmd}_"))


def _operator_chose_hold(monkeypatch) -> None:
    """The operator chose Hold for offboard loss (the SITL default is Land): a vehicle whose companion was
    killed stays airborne in its failsafe until the restarted companion is up, however long that takes
    (with Land it could be on the ground first on a loaded machine: a rejoin is then refused)."""
    from companion.ground import autopilot_setup

    monkeypatch.setitem(autopilot_setup.OPERATOR_PARAMS["px4"], "COM_OBL_RC_ACT", 5.0)


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_a_companion_restarted_while_its_vehicle_is_in_failsafe_never_takes_over(procs, tmp_path, monkeypatch):
    from pymavlink.dialects.v20 import common as mav
    from pymavlink import mavutil

    _operator_chose_hold(monkeypatch)

    sc = scenario.load(DATA / "sitl_solo.toml")
    ports = free_udp_ports(1)
    zport = free_tcp_port()
    cfgs = fleet_configs_for_scenario(sc, tmp_path / "fleet", port_base=ports[0],
                                      zenoh_endpoint=f"tcp/127.0.0.1:{zport}", run_dir=tmp_path / "logs")
    truth = tmp_path / "truth.json"
    sim_port = free_udp_ports(1)[0]
    sim = procs.start(["-m", "sim", "--world", str(sc.path), "--port-base", str(ports[0]), "--truth", str(truth),
                       "--home-delay", "0.5", "--local-port-base", str(sim_port)], "sim")
    configure_sim_autopilots(sc, ports[0])          # COM_OBL_RC_ACT = Hold, as a careful operator
    logs = tmp_path / "logs" / "leader"
    first = procs.start(["-m", "companion", "--config", str(cfgs["leader"]), "--log-dir", str(logs)], "leader1")
    jl = logs / "leader.jsonl"
    assert _wait(lambda: any(e["ev"] == "phase" and e["phase"] == "formation" for e in _events(jl)), 90.0), \
        first.log_path.read_text()[-3000:]
    time.sleep(1.0)
    os.killpg(first.pid, signal.SIGKILL)             # the companion dies in flight
    first.wait(5.0)
    time.sleep(2.5)                                  # the autopilot's offboard-loss failsafe engages (Hold)

    cfg = load_vehicle_config(cfgs["leader"])
    watcher_cfg = ZenohConfig(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{zport}",), lease_ms=1000)
    jl.rename(logs / "leader-first.jsonl")
    (logs / "leader.tlog").rename(logs / "leader-first.tlog")
    second = procs.start(["-m", "companion", "--config", str(cfgs["leader"]), "--log-dir", str(logs)], "leader2")
    with ZenohBus(cfg.fleet, "watcher", watcher_cfg) as bus:
        # it publishes its vehicle's real state (armed, in the air, phase stopped): the others can avoid it
        def seen_passive():
            rec = bus.last_received("leader", Kind.STATE)
            return rec is not None and rec.msg.phase is Phase.STOPPED and rec.msg.armed and rec.msg.pos_ned_m[2] < -1.5
        assert _wait(seen_passive, 40.0), second.log_path.read_text()[-3000:]
    ev = _events(jl)
    passive = next(e for e in ev if e["ev"] == "passive")
    assert "armed" in passive["reason"]
    assert not any(e["ev"] in ("takeoff", "offboard_requested", "offboard", "stream_started") for e in ev)
    assert "--rejoin" in second.log_path.read_text()
    time.sleep(2.0)
    assert second.poll() is None                     # still passive, still publishing
    # the pilot lands it: the passive companion ends (exit 1) once it is disarmed on the ground
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sim_port}", source_system=250, source_component=190)
    try:
        for _ in range(3):
            gcs.mav.command_long_send(1, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, float("nan"), float("nan"),
                                      float("nan"), float("nan"))
            time.sleep(0.3)
    finally:
        gcs.close()
    assert second.wait(60.0) == 1, second.log_path.read_text()[-3000:]
    assert next(e for e in _events(jl) if e["ev"] == "end")["outcome"] == "passive"
    # everything the passive companion sent (its own tlog): telemetry requests and parameter reads only; no
    # heartbeat (it would feed an ArduPilot GCS failsafe), no setpoint, no mode, arm or take-off command
    sent = []
    tlog = mavutil.mavlink_connection(str(logs / "leader.tlog"))
    while (m := tlog.recv_match()) is not None:
        if m.get_srcComponent() == 191:
            sent.append(m)
    tlog.close()
    kinds = {m.get_type() for m in sent}
    assert "PARAM_REQUEST_READ" in kinds     # the record holds what it sent
    assert kinds <= {"COMMAND_LONG", "PARAM_REQUEST_READ"}, kinds
    assert {m.command for m in sent if m.get_type() == "COMMAND_LONG"} <= {
        mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_REQUEST_MESSAGE}
    assert procs.stop(sim) == 0
    st = json.loads(truth.read_text())["vehicles_detail"][0]["stats"]
    # only the first companion's commands: one arm, one take-off, one offboard request; none after the restart
    assert _commands(st, mav.MAV_CMD_COMPONENT_ARM_DISARM) == 1, st
    assert _commands(st, mav.MAV_CMD_NAV_TAKEOFF) == 1, st
    assert _commands(st, mav.MAV_CMD_DO_SET_MODE) == 1, st


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_rejoin_is_the_operators_explicit_order_and_is_logged(procs, tmp_path, monkeypatch):
    """``--rejoin`` takes control again without arming or taking off (a leader then lands)."""
    from pymavlink.dialects.v20 import common as mav

    _operator_chose_hold(monkeypatch)

    sc = scenario.load(DATA / "sitl_solo.toml")
    ports = free_udp_ports(1)
    cfgs = fleet_configs_for_scenario(sc, tmp_path / "fleet", port_base=ports[0],
                                      zenoh_endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", run_dir=tmp_path / "logs")
    truth = tmp_path / "truth.json"
    sim = procs.start(["-m", "sim", "--world", str(sc.path), "--port-base", str(ports[0]), "--truth", str(truth),
                       "--home-delay", "0.5"], "sim")
    configure_sim_autopilots(sc, ports[0])
    logs = tmp_path / "logs" / "leader"
    first = procs.start(["-m", "companion", "--config", str(cfgs["leader"]), "--log-dir", str(logs)], "leader1")
    jl = logs / "leader.jsonl"
    assert _wait(lambda: any(e["ev"] == "phase" and e["phase"] == "formation" for e in _events(jl)), 90.0), \
        first.log_path.read_text()[-3000:]
    os.killpg(first.pid, signal.SIGKILL)
    first.wait(5.0)
    time.sleep(2.5)                                  # in the autopilot's Hold
    jl.rename(logs / "leader-first.jsonl")
    second = procs.start(["-m", "companion", "--config", str(cfgs["leader"]), "--log-dir", str(logs), "--rejoin"],
                         "leader2")
    assert second.wait(90.0) == 1, second.log_path.read_text()[-3000:]
    ev = _events(jl)
    assert next(e for e in ev if e["ev"] == "rejoin")["reason"].startswith("the vehicle is already armed")
    assert any(e["ev"] == "offboard" for e in ev) and not any(e["ev"] == "takeoff" for e in ev)
    assert any(e["ev"] == "phase" and e["phase"] == "landed" for e in ev)
    assert "--rejoin: the operator allows" in second.log_path.read_text()
    assert procs.stop(sim) == 0
    st = json.loads(truth.read_text())["vehicles_detail"][0]["stats"]
    assert _commands(st, mav.MAV_CMD_COMPONENT_ARM_DISARM) == 1, st     # never armed again
    assert _commands(st, mav.MAV_CMD_NAV_TAKEOFF) == 1, st
    assert st.get("cmd_176_accepted", 0) >= 2, st                      # offboard again, then hold


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_a_follower_rejoins_the_formation_on_the_operators_order(procs, tmp_path, monkeypatch):
    """Trio: f1's companion is killed in flight (its autopilot holds), restarted with ``--rejoin``: it takes
    control without arming or taking off, flies the formation to the end and lands with the fleet."""
    from pymavlink.dialects.v20 import common as mav

    _operator_chose_hold(monkeypatch)

    sc = scenario.load(DATA / "sitl_trio.toml")
    ports = free_udp_ports(len(sc.vehicles))
    cfgs = fleet_configs_for_scenario(sc, tmp_path / "fleet", port_base=ports[0],
                                      zenoh_endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", run_dir=tmp_path / "logs")
    truth = tmp_path / "truth.json"
    sim = procs.start(["-m", "sim", "--world", str(sc.path), "--port-base", str(ports[0]), "--truth", str(truth),
                       "--home-delay", "0.5"], "sim")
    configure_sim_autopilots(sc, ports[0])
    comps = {v.name: procs.start(["-m", "companion", "--config", str(cfgs[v.name]), "--log-dir",
                                  str(tmp_path / "logs" / v.name)], v.name) for v in sc.vehicles}
    jl = {v.name: tmp_path / "logs" / v.name / f"{v.name}.jsonl" for v in sc.vehicles}
    assert _wait(lambda: any(e["ev"] == "phase" and e["phase"] == "formation" for e in _events(jl["f1"])), 180.0), \
        comps["f1"].log_path.read_text()[-3000:]
    time.sleep(1.0)
    os.killpg(comps["f1"].pid, signal.SIGKILL)
    comps["f1"].wait(5.0)
    time.sleep(2.5)
    jl["f1"].rename(tmp_path / "logs" / "f1" / "f1-first.jsonl")
    again = procs.start(["-m", "companion", "--config", str(cfgs["f1"]), "--log-dir", str(tmp_path / "logs" / "f1"),
                         "--rejoin"], "f1-rejoin")
    rcs = {"leader": comps["leader"].wait(240.0), "f2": comps["f2"].wait(60.0), "f1": again.wait(60.0)}
    assert rcs == {"leader": 0, "f2": 0, "f1": 0}, (rcs, again.log_path.read_text()[-3000:])
    ev = _events(jl["f1"])
    assert any(e["ev"] == "rejoin" for e in ev) and not any(e["ev"] == "takeoff" for e in ev)
    assert any(e["ev"] == "phase" and e["phase"] == "formation" for e in ev)
    assert procs.stop(sim) == 0
    data = json.loads(truth.read_text())
    assert data["collisions"] == 0
    f1 = next(d for d in data["vehicles_detail"] if d["name"] == "f1")
    assert _commands(f1["stats"], mav.MAV_CMD_COMPONENT_ARM_DISARM) == 1, f1["stats"]    # never armed again
    assert _commands(f1["stats"], mav.MAV_CMD_NAV_TAKEOFF) == 1 and not f1["armed"], f1
