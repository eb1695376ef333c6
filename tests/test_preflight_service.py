"""Pre-flight checks through real processes (the simulator and ``python -m companion``): the wrong
autopilot and an unsafe offboard-loss failsafe stop the companion with exit 2 before it arms; the
operator option lets it set the failsafe instead (logged)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion import scenario
from companion.onboard.config import fleet_configs_for_scenario
from tests.conftest import ROOT, free_tcp_port, free_udp_ports

DATA = Path(__file__).parent / "data"


def _setup(tmp_path, procs, autopilot="px4"):
    sc = scenario.load(DATA / "sitl_solo.toml")
    ports = free_udp_ports(1)
    cfgs = fleet_configs_for_scenario(sc, tmp_path / "fleet", port_base=ports[0],
                                      zenoh_endpoint=f"tcp/127.0.0.1:{free_tcp_port()}", run_dir=tmp_path / "logs",
                                      autopilot=autopilot)
    truth = tmp_path / "truth.json"
    sim = procs.start(["-m", "sim", "--world", str(sc.path), "--port-base", str(ports[0]), "--truth", str(truth),
                       "--home-delay", "0.5"], "sim")
    return cfgs["leader"], sim, truth, ports[0]


def _run(cfg: Path, log_dir: Path, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "companion", "--config", str(cfg), "--log-dir", str(log_dir)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s)


def _events(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.exists() else []


def _no_arming(procs, sim, truth):
    assert procs.stop(sim) == 0
    st = json.loads(truth.read_text())["vehicles_detail"][0]["stats"]
    assert not any(k.startswith(("cmd_400_", "cmd_22_")) for k in st), st


@pytest.mark.network
def test_a_heartbeat_from_another_autopilot_than_configured_exits_2_before_arming(procs, tmp_path):
    cfg, sim, truth, _ = _setup(tmp_path, procs, autopilot="ardupilot")
    res = _run(cfg, tmp_path / "logs" / "leader")
    assert res.returncode == 2, res.stderr[-2000:]
    assert "mavlink.autopilot" in res.stderr and "'ardupilot'" in res.stderr and "PX4" in res.stderr
    assert "fix:" in res.stderr and "Traceback" not in res.stderr
    _no_arming(procs, sim, truth)


@pytest.mark.network
def test_an_offboard_loss_failsafe_that_returns_is_refused_with_the_parameter_value_and_fix(procs, tmp_path):
    cfg, sim, truth, _ = _setup(tmp_path, procs)      # the simulator's default COM_OBL_RC_ACT = 0: Return
    res = _run(cfg, tmp_path / "logs" / "leader")
    assert res.returncode == 2, res.stderr[-2000:]
    err = res.stderr
    assert "COM_OBL_RC_ACT = 0" in err and "return" in err and "fix: set COM_OBL_RC_ACT = 4 (land) or 5 (hold)" in err
    _no_arming(procs, sim, truth)


@pytest.mark.network
def test_the_operator_option_sets_the_failsafe_and_logs_it(procs, tmp_path):
    cfg, sim, truth, _ = _setup(tmp_path, procs)
    cfg.write_text(cfg.read_text() + "\n[failsafe]\nset_autopilot_params = true\n")
    log_dir = tmp_path / "logs" / "leader"
    comp = procs.start(["-m", "companion", "--config", str(cfg), "--log-dir", str(log_dir)], "leader")
    jl = log_dir / "leader.jsonl"
    end = time.monotonic() + 60
    while time.monotonic() < end and not any(e["ev"] == "phase" and e["phase"] == "ready" for e in _events(jl)):
        time.sleep(0.1)
    ev = _events(jl)
    sets = {e["name"]: e["value"] for e in ev if e["ev"] == "param_set"}
    assert sets == {"COM_OBL_RC_ACT": 4.0}, (sets, comp.log_path.read_text()[-2000:])
    audit = next(e for e in ev if e["ev"] == "failsafe_audit")
    assert audit["action"] == "land" and "COM_OBL_RC_ACT = 4" in audit["text"]
    assert "COM_OBL_RC_ACT set to 4" in comp.log_path.read_text()
    procs.stop(comp)


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_a_start_up_failure_after_take_off_lands_the_vehicle_never_leaves_it_hovering(procs, tmp_path):
    from companion.ground.sitl import configure_sim_autopilots

    cfg, sim, truth, port = _setup(tmp_path, procs)
    configure_sim_autopilots(scenario.load(DATA / "sitl_solo.toml"), port)
    # a take-off that cannot finish in time: the check fails with the vehicle climbing
    cfg.write_text(cfg.read_text() + "\n[startup]\ntakeoff_timeout_s = 1.5\n")
    res = _run(cfg, tmp_path / "logs" / "leader", timeout_s=120.0)
    assert res.returncode == 3, res.stderr[-2000:]
    ev = _events(tmp_path / "logs" / "leader" / "leader.jsonl")
    abort = next(e for e in ev if e["ev"] == "startup_abort")
    assert "takeoff did not end hovering" in abort["reason"]
    assert any(e["ev"] == "phase" and e["phase"] == "landed" for e in ev)
    assert procs.stop(sim) == 0
    veh = json.loads(truth.read_text())["vehicles_detail"][0]
    assert not veh["armed"] and veh["final_mode"] == "LAND", veh
    assert veh["stats"].get("cmd_21_accepted", 0) >= 1, veh["stats"]
