"""Zenoh bus with real sessions on loopback: cross-process state/plan, liveliness, malformed input,
staleness. Multicast scouting and shared memory are off in every session; every session is closed."""
from __future__ import annotations

import os
import signal
import time

import pytest
import zenoh

from companion.onboard.bus import Kind, ZenohBus, key, zenoh_config
from companion.onboard.config import ZenohConfig
from companion.onboard.messages import FlightMode, Phase, PlanMsg, StateMsg
from companion.scenario import Role
from tests.conftest import free_tcp_port

FLEET = "tbus"


def _cfg(port: int, listen: bool) -> ZenohConfig:
    ep = f"tcp/127.0.0.1:{port}"
    return (ZenohConfig(listen=(ep,), lease_ms=500) if listen
            else ZenohConfig(listen=("tcp/127.0.0.1:0",), connect=(ep,), lease_ms=500))


def _peer(procs, port: int, name: str, *extra: str):
    return procs.start(["-m", "companion.onboard.bus", "peer", "--fleet", FLEET, "--name", name, "--connect",
                        f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0", "--lease-ms", "500",
                        "--rate-hz", "50", "--plan-hz", "5", *extra], name)


def _state(name: str, t: float) -> StateMsg:
    return StateMsg(name, t, (1.0, 2.0, -3.0), (0.0, 0.0, 0.0), 0.0, Role.LEADER, FlightMode.OFFBOARD, True,
                    Phase.FORMATION)


def _wait(pred, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def test_session_config_has_multicast_and_shm_off_and_the_lease():
    conf = zenoh_config(ZenohConfig(listen=("tcp/127.0.0.1:0",), lease_ms=700))
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("transport/shared_memory/enabled") == "false"
    assert conf.get_json("scouting/gossip/enabled") == "true"
    assert conf.get_json("transport/link/tx/lease") == "700"
    assert conf.get_json("mode") == '"peer"'


def test_two_buses_in_one_process_with_an_injected_clock_respect_staleness():
    port = free_tcp_port()
    now = [100.0]
    with ZenohBus(FLEET, "leader", _cfg(port, True)) as a, \
            ZenohBus(FLEET, "f1", _cfg(port, False), clock=lambda: now[0]) as b:
        assert b.wait_for(lambda bus: "leader" in bus.alive_peers(), 5.0)
        assert a.wait_for(lambda bus: "f1" in bus.alive_peers(), 5.0)
        msg = _state("leader", 1.7e9)
        assert _wait(lambda: (a.publish_state(msg), b.last_received("leader", Kind.STATE))[1] is not None, 5.0)
        assert b.last_received("leader", Kind.STATE).recv_s == 100.0
        assert b.peer_state("leader", now=100.9, max_age_s=1.0) == msg
        assert b.peer_state("leader", now=101.1, max_age_s=1.0) is None
        assert b.peer_state("f2", now=100.0, max_age_s=1.0) is None
        assert a.wait_for(lambda bus: bus.stats.dropped_own >= 1, 2.0)  # own echo arrives, is ignored
        assert a.peer_state("leader", 0.0, 1e9) is None
        with pytest.raises(ValueError):
            b.publish_state(msg)  # a bus only publishes its own vehicle's messages
        assert b.stats.accepted >= 1 and b.stats.dropped_malformed == 0
    assert not a.is_open and not b.is_open


def test_the_session_is_closed_when_the_with_block_raises():
    bus = ZenohBus(FLEET, "x1", ZenohConfig(listen=(f"tcp/127.0.0.1:{free_tcp_port()}",)))
    with pytest.raises(RuntimeError, match="boom"):
        with bus:
            assert bus.is_open
            raise RuntimeError("boom")
    assert not bus.is_open
    with pytest.raises(RuntimeError, match="not open"):
        bus.publish_state(_state("x1", 1.0))


@pytest.mark.slow
def test_state_and_plan_from_another_process_arrive_and_die_with_it(procs):
    """(a) state and plan arrive and decode across processes, staleness is respected; (b) a killed peer
    leaves alive_peers() within 1 s and its data is not used any more."""
    port = free_tcp_port()
    with ZenohBus(FLEET, "leader", _cfg(port, True)) as bus:
        p = _peer(procs, port, "p1")
        # the peer's first plan can arrive before its first state (a slow start under load): wait for both
        assert bus.wait_for(lambda b: b.last_received("p1", Kind.PLAN) is not None
                            and b.peer_state("p1", time.monotonic(), max_age_s=0.5) is not None, 20.0), \
            p.log_path.read_text()
        assert bus.wait_for(lambda b: "p1" in b.alive_peers(), 5.0)   # its token may come after its data
        now = time.monotonic()
        st = bus.peer_state("p1", now, max_age_s=0.5)
        assert isinstance(st, StateMsg) and st.vehicle == "p1" and st.phase is Phase.FORMATION
        plan = bus.peer_plan("p1", now, max_age_s=1.0)
        assert isinstance(plan, PlanMsg) and len(plan.trajectory.elements) == 10
        assert bus.peer_state("p1", now + 10.0, max_age_s=0.5) is None  # stale by then
        # one-way latency: the demo peer stamps t_s with its CLOCK_MONOTONIC (shared by processes)
        lat = []
        for _ in range(40):
            bus.wait_for(lambda b: False, 0.02)
            r = bus.last_received("p1", Kind.STATE)
            lat.append(r.recv_s - r.msg.t_s)
        lat.sort()
        print(f"cross-process state latency: p50 {1e3 * lat[20]:.2f} ms, max {1e3 * lat[-1]:.2f} ms")
        assert lat[20] < 0.05

        os.killpg(p.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        assert bus.wait_for(lambda b: "p1" not in b.alive_peers(), 1.0)
        print(f"killed peer gone after {1e3 * (time.monotonic() - t_kill):.1f} ms")
        assert bus.peer_state("p1", time.monotonic(), max_age_s=10.0) is None
        assert bus.last_received("p1", Kind.STATE) is not None  # last known position stays available
        assert bus.stats.peers_left == 1 and bus.stats.callback_errors == 0


@pytest.mark.slow
def test_malformed_and_foreign_payloads_are_counted_and_dropped_while_good_ones_flow(procs):
    """(c) raw garbage on a peer's state key never reaches the tables and never stops the good stream."""
    port = free_tcp_port()
    raw_conf = zenoh_config(_cfg(port, False))
    with ZenohBus(FLEET, "leader", _cfg(port, True)) as bus, zenoh.open(raw_conf) as raw:
        _peer(procs, port, "p1")
        assert bus.wait_for(lambda b: b.last_received("p1", Kind.STATE) is not None, 20.0)
        base = bus.stats
        garbage = [b"", b"\x00" * 5, b"FM\x01\x01\x02p1" + b"\xff" * 68, os.urandom(300),
                   _state("p1", 1.0).encode()[:-1], b"FM\x07\x01\x02p1" + b"\x00" * 68]
        foreign = _state("intruder", 1.0).encode()
        key_p1 = key(FLEET, "p1", Kind.STATE)
        for _ in range(5):
            for g in garbage:
                raw.put(key_p1, g)
            raw.put(key_p1, foreign)
            raw.put(key(FLEET, "p1", Kind.PLAN), _state("p1", 1.0).encode())  # state bytes on a plan key
        n_bad = 5 * (len(garbage) + 1)
        assert bus.wait_for(lambda b: b.stats.dropped_malformed - base.dropped_malformed >= n_bad, 5.0), bus.stats
        assert bus.wait_for(lambda b: b.stats.dropped_foreign - base.dropped_foreign >= 5, 5.0)
        accepted = bus.stats.accepted
        assert bus.wait_for(lambda b: b.stats.accepted >= accepted + 10, 5.0)  # good ones keep arriving
        st = bus.peer_state("p1", time.monotonic(), 0.5)
        assert st is not None and st.t_s > 1.0  # never the foreign/garbage values
        assert "intruder" not in bus.known_peers()
        assert bus.stats.callback_errors == 0


@pytest.mark.slow
def test_a_peer_that_stops_publishing_but_stays_alive_goes_stale(procs):
    """(d) alive by liveliness, but its state is too old: peer_state gives None after max_age."""
    port = free_tcp_port()
    with ZenohBus(FLEET, "leader", _cfg(port, True)) as bus:
        _peer(procs, port, "p1", "--stop-state-after-s", "2.5")
        assert bus.wait_for(lambda b: b.peer_state("p1", time.monotonic(), 0.3) is not None, 20.0)
        assert bus.wait_for(lambda b: b.peer_state("p1", time.monotonic(), 0.3) is None, 5.0)
        last = bus.last_received("p1", Kind.STATE)
        time.sleep(0.3)
        assert bus.last_received("p1", Kind.STATE) == last  # nothing new: it really stopped
        assert "p1" in bus.alive_peers()
        assert bus.peer_state("p1", last.recv_s + 0.29, 0.3) is not None
        assert bus.peer_state("p1", last.recv_s + 0.31, 0.3) is None


@pytest.mark.slow
def test_a_frozen_peer_is_declared_dead_when_its_lease_expires(procs):
    """A frozen process keeps its sockets open: only its 500 ms lease reveals it (docs/ZENOH.md: ~0.4 s)."""
    port = free_tcp_port()
    with ZenohBus(FLEET, "leader", _cfg(port, True)) as bus:
        p = _peer(procs, port, "p1")
        assert bus.wait_for(lambda b: b.peer_state("p1", time.monotonic(), 0.5) is not None, 20.0)
        os.killpg(p.pid, signal.SIGSTOP)
        try:
            t0 = time.monotonic()
            assert bus.wait_for(lambda b: "p1" not in b.alive_peers(), 2.0)
            print(f"frozen peer (lease 500 ms) declared dead after {1e3 * (time.monotonic() - t0):.0f} ms")
            assert bus.peer_state("p1", time.monotonic(), 10.0) is None
        finally:
            os.killpg(p.pid, signal.SIGKILL)  # also ends a stopped process at once
            p.wait(5)


def test_a_session_that_cannot_open_raises_bus_error_naming_the_endpoint_and_the_fix():
    from companion.onboard.bus import BusError

    bus = ZenohBus(FLEET, "x1", ZenohConfig(listen=("tcp/192.0.2.1:7447",)))  # TEST-NET-1: never on this host
    with pytest.raises(BusError, match=r"tcp/192.0.2.1:7447.*fix: listen on an address of this host"):
        bus.open()
    assert not bus.is_open


def test_the_plan_a_peer_flew_when_its_last_state_came_is_kept_while_newer_plans_arrive():
    # a companion that no longer hears its autopilot stops publishing states but may go on publishing
    # plans: the receivers keep the plan that was its latest when its last state came
    from companion.core.elements import Element, Trajectory

    port = free_tcp_port()
    with ZenohBus(FLEET, "leader", _cfg(port, True)) as a, ZenohBus(FLEET, "f1", _cfg(port, False)) as b:
        assert b.wait_for(lambda bus: "leader" in bus.alive_peers(), 5.0)
        t = 1.7e9

        def plan(seq: int, vt: float) -> PlanMsg:
            return PlanMsg.from_trajectory("leader", vt, seq, Trajectory(vt, (seq, 0.0, -2.0), 0.0,
                                                                         [Element(1.0, 0.0, 0.0, 5.0)]))

        def last(kind):
            r = b.last_received("leader", kind)
            return None if r is None else r.msg

        assert b.plan_at_last_state("leader") is None
        a.publish_plan(plan(1, t))
        assert _wait(lambda: last(Kind.PLAN) is not None, 5.0)
        a.publish_state(_state("leader", t + 0.1))
        assert _wait(lambda: last(Kind.STATE) is not None, 5.0)
        assert b.plan_at_last_state("leader").msg.seq == 1
        a.publish_plan(plan(2, t + 0.5))          # no state any more
        assert _wait(lambda: last(Kind.PLAN) is not None and last(Kind.PLAN).seq == 2, 5.0)
        assert b.plan_at_last_state("leader").msg.seq == 1
        a.publish_state(_state("leader", t + 0.6))  # heard again: the plan it flies now
        assert _wait(lambda: last(Kind.STATE).t_s == t + 0.6, 5.0)
        assert b.plan_at_last_state("leader").msg.seq == 2
