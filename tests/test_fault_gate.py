"""Faults only when asked: a scenario's [[fault]] tables are refused by the service unless it is started
with --inject-faults, and the flag is refused unless the fleet is a simulated one (real processes)."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion import scenario
from companion.ground.lifetime import die_with_parent
from companion.onboard.config import ConfigError, fleet_configs_for_scenario, load_vehicle_config
from companion.onboard.fault_gate import check_fault_injection
from tests.conftest import ROOT, field_example_with_keys, free_tcp_port, free_udp_ports

FAULTY = ROOT / "config" / "scenarios" / "follower_failure.toml"     # f2 stops at 6 s


def _fleet(tmp_path: Path, path: Path = FAULTY):
    sc = scenario.load(path)
    ports = free_udp_ports(len(sc.vehicles))
    zport = free_tcp_port()
    cfgs = fleet_configs_for_scenario(sc, tmp_path / "fleet", port_base=ports[0],
                                      zenoh_endpoint=f"tcp/127.0.0.1:{zport}", run_dir=tmp_path / "logs")
    return sc, cfgs, ports[0], zport


def _companion(cfg: Path, log_dir: Path, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "companion", "--config", str(cfg), "--log-dir", str(log_dir),
                             *extra], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=die_with_parent())


class _Watch:
    """Holds a vehicle's MAVLink UDP port and the Zenoh rendezvous TCP port: anything the companion sends
    or connects there shows."""

    def __init__(self, udp_port: int, tcp_port: int):
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", udp_port))
        self.udp.settimeout(0.2)
        self.tcp = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.tcp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.tcp.bind(("127.0.0.1", tcp_port))
        self.tcp.listen(4)
        self.tcp.settimeout(0.2)

    def untouched(self) -> bool:
        try:
            self.udp.recvfrom(100)
            return False
        except socket.timeout:
            pass
        try:
            conn, _ = self.tcp.accept()
            conn.close()
            return False
        except socket.timeout:
            return True

    def close(self):
        self.udp.close()
        self.tcp.close()


def _finish(p: subprocess.Popen, timeout_s: float = 30.0) -> tuple[int, str]:
    try:
        _, err = p.communicate(timeout=timeout_s)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5.0)
    return p.returncode, err


@pytest.mark.network
def test_a_fault_in_the_scenario_without_the_flag_exits_2_before_any_socket_opens(tmp_path):
    sc, cfgs, port_base, zport = _fleet(tmp_path)
    i = [v.name for v in sc.vehicles].index("f1")
    watch = _Watch(port_base + i, zport)
    try:
        rc, err = _finish(_companion(cfgs["f1"], tmp_path / "logs" / "f1"))
        assert rc == 2, err
        assert f"{FAULTY.relative_to(ROOT)}: fault: " in err and "f2 stop at 6 s" in err, err
        assert "fix: remove the [[fault]] tables" in err and "--inject-faults" in err, err
        assert "Traceback" not in err
        assert not (tmp_path / "logs" / "f1" / "f1.jsonl").exists()       # the service never started
        assert watch.untouched()                                          # no MAVLink, no Zenoh
    finally:
        watch.close()


@pytest.mark.network
def test_the_flag_on_a_fleet_that_is_not_simulated_exits_2_before_any_socket_opens(tmp_path):
    sc, cfgs, port_base, zport = _fleet(tmp_path)
    fleet_file = tmp_path / "fleet" / "fleet.toml"
    text = fleet_file.read_text()
    assert "simulated = true" in text                                     # the SITL driver's marker
    fleet_file.write_text(text.replace("simulated = true", ""))
    i = [v.name for v in sc.vehicles].index("f1")
    watch = _Watch(port_base + i, zport)
    try:
        rc, err = _finish(_companion(cfgs["f1"], tmp_path / "logs" / "f1", "--inject-faults"))
        assert rc == 2, err
        assert "fleet.toml: fleet.simulated: --inject-faults was given but this fleet is not a simulated one" in err
        assert "fix: " in err and "Traceback" not in err, err
        assert watch.untouched()
    finally:
        watch.close()


@pytest.mark.fleet
@pytest.mark.network
def test_the_flag_on_a_simulated_fleet_lets_the_service_start(tmp_path):
    """The SITL driver's way: simulated fleet + --inject-faults gets past the gate (the service starts and
    waits for its autopilot; stopped here)."""
    _, cfgs, _, _ = _fleet(tmp_path)
    logs = tmp_path / "logs" / "f1"
    p = _companion(cfgs["f1"], logs, "--inject-faults")
    try:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not (logs / "f1.jsonl").exists() and p.poll() is None:
            time.sleep(0.1)
        assert p.poll() is None and (logs / "f1.jsonl").exists(), p.stderr.read() if p.poll() is not None else ""
    finally:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(15.0)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5.0)
        p.stdout.close()
        p.stderr.close()


def test_a_scenario_without_faults_needs_no_flag(tmp_path):
    sc, cfgs, _, _ = _fleet(tmp_path, ROOT / "config" / "scenarios" / "leader_avoidance.toml")
    assert not sc.faults
    check_fault_injection(load_vehicle_config(cfgs["f1"]), sc, inject_faults=False)


def test_field_and_demo_fleets(tmp_path):
    """The field example is not simulated (the flag is refused there); the SITL demo fleet is."""
    field = load_vehicle_config(field_example_with_keys(tmp_path) / "f1.toml")
    assert not field.simulated
    with pytest.raises(ConfigError, match="fleet.simulated"):
        check_fault_injection(field, field.load_scenario(), inject_faults=True)
    assert load_vehicle_config(ROOT / "config" / "fleets" / "sitl_demo" / "f1.toml").simulated


# (udpin:0.0.0.0 is refused before this rule, as an unpinned listen on every interface: tests/test_config.py)
@pytest.mark.parametrize("url", ["udpout:192.168.1.5:14550", "udpin:10.42.0.11:14540",
                                 "udpin:198.20.0.1:14540", "/dev/ttyUSB0", "serial:/dev/ttyAMA0:921600"])
def test_a_simulated_fleet_cannot_reach_a_real_autopilot(tmp_path, url):
    """Marking a field fleet simulated by mistake does not pass: its links must be loopback UDP (or the
    never-routed test block of a multi-host SITL)."""
    _, cfgs, _, _ = _fleet(tmp_path)
    f1 = cfgs["f1"]
    text = f1.read_text()
    start = text.index('url = "')
    end = text.index('"', start + 7)
    f1.write_text(text[:start] + f'url = "{url}"' + text[end + 1:])
    with pytest.raises(ConfigError) as e:
        load_vehicle_config(f1)
    msg = str(e.value)
    assert "fleet.toml: fleet.simulated: " in msg and url in msg and "fix: " in msg, msg


@pytest.mark.parametrize("url", ["udpin:127.0.0.1:14541", "udpout:localhost:14541", "udpin:198.19.3.2:14540",
                                 "udpin:198.18.0.7:14540"])
def test_a_simulated_fleet_may_use_loopback_or_the_test_network(tmp_path, url):
    _, cfgs, _, _ = _fleet(tmp_path)
    f1 = cfgs["f1"]
    text = f1.read_text()
    start = text.index('url = "')
    end = text.index('"', start + 7)
    f1.write_text(text[:start] + f'url = "{url}"' + text[end + 1:])
    assert load_vehicle_config(f1).simulated
