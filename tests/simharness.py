"""Helpers for tests that run the simulator as a real process and talk to it over loopback UDP."""
from __future__ import annotations

import json
import math
import socket
import time
from pathlib import Path

from pymavlink import mavutil

from conftest import ProcessGroup, free_udp_ports


def start_sim(procs: ProcessGroup, n: int = 1, *extra: str, world: Path | None = None, speedup: float = 1.0,
              name: str = "sim"):
    """Start ``python -m sim`` on a free block of ports; returns (process, ports, truth_path)."""
    ports = free_udp_ports(n)
    truth = procs.tmp_path / f"{name}-truth.json"
    args = ["-m", "sim", "--port-base", str(ports[0]), "--speedup", str(speedup), "--home-delay", "0.5",
            "--truth", str(truth), "--log-level", "INFO"]
    if world is not None:
        args += ["--world", str(world)]
    else:
        args += ["--vehicles", str(n)]
    proc = procs.start(args + list(extra), name)
    return proc, ports, truth


class Client:
    """A pymavlink GCS-like client on one vehicle's API port."""

    def __init__(self, port: int, sysid: int = 1, timeout: float = 10.0):
        self.m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=245, source_component=190)
        self.m.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sysid = sysid
        hb = self.m.wait_heartbeat(timeout=timeout)
        assert hb is not None, f"no heartbeat on port {port}"
        assert self.m.target_system == sysid

    def close(self):
        self.m.close()

    def recv(self, types, timeout=3.0, cond=None):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.m.recv_match(type=types, blocking=True, timeout=max(0.01, deadline - time.monotonic()))
            if msg is not None and msg.get_srcSystem() == self.sysid and (cond is None or cond(msg)):
                return msg
        return None

    def drain(self):
        """Drop what queued up while the test looked elsewhere (a full socket buffer drops new datagrams)."""
        while self.m.recv_match(blocking=False) is not None:
            pass

    def command(self, cmd, *params, timeout=3.0, retries=3):
        """COMMAND_LONG with retransmission, as MAVSDK and MAVProxy do (the vehicle is idempotent)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.drain()
        for attempt in range(retries):
            self.m.mav.command_long_send(self.sysid, 1, cmd, attempt, *p)
            ack = self.recv("COMMAND_ACK", timeout / retries, cond=lambda a: a.command == cmd)
            if ack is not None:
                if cmd == 176:  # PX4 acks DO_SET_MODE twice: ACCEPTED at once, then the verdict
                    later = self.recv("COMMAND_ACK", 0.3, cond=lambda a: a.command == cmd)
                    if later is not None:
                        ack = later
                return ack.result
        raise AssertionError(f"no COMMAND_ACK for {cmd}")

    def heartbeat(self, timeout=3.0):
        return self.recv("HEARTBEAT", timeout)

    def wait_prearm(self, timeout=10.0):
        st = self.recv("SYS_STATUS", timeout,
                       cond=lambda s: s.onboard_control_sensors_health & mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK)
        assert st is not None, "prearm never became ok"

    def attitude_sp(self, q=(1.0, 0.0, 0.0, 0.0), thrust=0.5, mask=7):
        self.m.mav.set_attitude_target_send(0, self.sysid, 1, mask, list(q), 0.0, 0.0, 0.0, thrust)

    def wait_until(self, types, cond, timeout, keep_streaming=None):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if keep_streaming:
                keep_streaming()
            msg = self.m.recv_match(type=types, blocking=True, timeout=0.02)
            if msg is not None and msg.get_srcSystem() == self.sysid and cond(msg):
                return msg
        return None


def px4_mode(hb) -> tuple[int, int]:
    return (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF


def armed(hb) -> bool:
    return bool(hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def stop_and_read_truth(procs: ProcessGroup, proc, truth: Path) -> dict:
    rc = procs.stop(proc)
    assert rc == 0, f"sim exited with {rc}: {proc.log_path.read_text()[-2000:]}"
    return json.loads(truth.read_text())


def takeoff(c: Client, alt=None, timeout=20.0):
    c.wait_prearm()
    assert c.command(400, 1) == mavutil.mavlink.MAV_RESULT_ACCEPTED
    assert c.command(22, 0, 0, 0, math.nan, math.nan, math.nan,
                     math.nan if alt is None else alt) == mavutil.mavlink.MAV_RESULT_ACCEPTED
    # boot mode is LOITER too: first see TAKEOFF, then the LOITER it ends in
    assert c.wait_until("HEARTBEAT", lambda h: px4_mode(h) == (4, 2), timeout) is not None, "no AUTO.TAKEOFF"
    hb = c.wait_until("HEARTBEAT", lambda h: px4_mode(h) == (4, 3), timeout)
    assert hb is not None, "takeoff did not end in AUTO.LOITER"
    c.drain()
