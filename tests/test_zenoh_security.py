"""Attacks on the Zenoh bus, with real sessions in separate processes: strangers without a certificate,
a member forging another member's keys and token, replayed and far-future messages.

Every fleet here is the one ``./scripts/fly`` builds by default: mutual TLS with certificates from
``companion.ground.certs`` and Zenoh access control from ``zenoh_security.access_control``. Multicast
scouting and shared memory are off in every session; every session is closed.
"""
from __future__ import annotations

import json
import os
import signal
import sys
import time

import pytest
import zenoh

from companion.ground.certs import make_fleet_certs
from companion.onboard.bus import Kind, ZenohBus, key, zenoh_config
from companion.onboard.config import ZenohConfig
from companion.onboard.messages import FlightMode, Phase, StateMsg
from companion.onboard.zenoh_security import ReplayGuard, Verdict, access_control, endpoint_problem
from companion.scenario import Role
from tests.conftest import free_tcp_port

FLEET = "tsec"
MEMBERS = ["leader", "f1", "f2"]


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    fc = make_fleet_certs(d / "fleet", FLEET, MEMBERS, monitor=True)
    other = make_fleet_certs(d / "other", FLEET, MEMBERS, monitor=False)  # same names, another CA
    return fc, other


def _tls_cfg(fc, name: str, listen: str, connect: tuple[str, ...] = ()) -> ZenohConfig:
    m = fc.members[name] if name in fc.members else fc.monitor
    return ZenohConfig(listen=(listen,), connect=connect, lease_ms=500, tls_ca=fc.ca, tls_cert=m.cert,
                       tls_key=m.key, access_control=name in fc.members)


def _member_peer(procs, fc, name: str, ep: str):
    m = fc.members[name]
    return procs.start(["-m", "companion.onboard.bus", "peer", "--fleet", FLEET, "--name", name, "--connect", ep,
                        "--listen", "tls/127.0.0.1:0", "--lease-ms", "500", "--rate-hz", "50", "--plan-hz", "5",
                        "--tls-ca", str(fc.ca), "--tls-cert", str(m.cert), "--tls-key", str(m.key),
                        "--members", ",".join(MEMBERS)], name)


def _attacker(procs, name: str, *args: str):
    return procs.start(["-m", "companion.ground.attacks", "--fleet", FLEET, *args], name)


def _result(p, timeout_s: float = 30.0) -> dict:
    p.wait(timeout_s)
    lines = [ln for ln in p.log_path.read_text().splitlines() if ln.startswith("{")]
    assert lines, p.log_path.read_text()
    return json.loads(lines[-1])


# ----------------------------------------------------------------------------------------------------
# pure pieces


def test_replay_guard_accepts_only_newer_and_not_far_future_messages():
    g = ReplayGuard(max_future_s=2.0)
    assert g.check("leader", "state", 1, 100.0, 100.0) is Verdict.ACCEPT
    assert g.check("leader", "state", 1, 100.1, 100.1) is Verdict.REPLAYED       # same publication number
    assert g.check("leader", "state", 2, 99.0, 100.1) is Verdict.REPLAYED        # older vehicle time
    assert g.check("leader", "state", 3, 102.5, 100.2) is Verdict.FUTURE         # 2.3 s ahead of ours
    assert g.check("leader", "state", 3, 100.2, 100.2) is Verdict.ACCEPT         # the future one locked nothing
    assert g.check("leader", "plan", 1, 100.2, None) is Verdict.ACCEPT           # kinds are separate
    assert g.check("f1", "state", 1, 100.2, None) is Verdict.ACCEPT              # senders too
    g.forget("leader", ["state", "plan"])                                        # its session ended
    assert g.check("leader", "state", 1, 100.3, 100.3) is Verdict.ACCEPT         # a restart counts from 1


def test_access_control_lets_each_member_write_only_its_own_keys_and_readers_nothing():
    doc = access_control("fl", ["leader", "f1"], ["monitor"])
    assert doc["enabled"] and doc["default_permission"] == "deny"
    rules = {r["id"]: r for r in doc["rules"]}
    pol = {p["id"]: p for p in doc["policies"]}
    subj = {s["id"]: s["cert_common_names"] for s in doc["subjects"]}
    for m in ("leader", "f1"):
        own = rules[f"own_{m}"]
        assert own["key_exprs"] == [f"formation/fl/{m}/**"] and own["flows"] == ["ingress"]
        assert {"put", "liveliness_token"} <= set(own["messages"])
        assert subj[f"member_{m}"] == [m] and f"own_{m}" in pol[f"member_{m}"]["rules"]
    ingress_writes = [r for rid in pol["reader_monitor"]["rules"] for r in [rules[rid]]
                      if "ingress" in r["flows"] and {"put", "liveliness_token"} & set(r["messages"])]
    assert ingress_writes == []  # the monitor may only subscribe
    assert "declare_subscriber" in rules["read_fleet"]["messages"]  # else publishers never learn of readers
    # Zenoh accepts the document as it is
    conf = zenoh.Config()
    conf.insert_json5("access_control", json.dumps(doc))


def test_endpoint_problems():
    assert endpoint_problem("tls/127.0.0.1:7447", listen=False) is None
    assert endpoint_problem("tcp/[::1]:0", listen=True) is None
    assert endpoint_problem("tcp/vehicle-2.local:7447#iface=eth0", listen=False) is None
    assert "port" in endpoint_problem("tcp/notanip", listen=False)
    assert "65535" in endpoint_problem("tcp/127.0.0.1:99999", listen=True)
    assert "unknown protocol" in endpoint_problem("http/127.0.0.1:80", listen=False)
    assert "IPv6" in endpoint_problem("tcp/[zz]:1", listen=False)


def test_the_session_config_of_a_secure_member_is_tls_only_with_access_control(certs):
    fc, _ = certs
    conf = zenoh_config(_tls_cfg(fc, "f1", "tls/127.0.0.1:0"), FLEET, MEMBERS)
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls", "quic"]
    assert conf.get_json("transport/link/tls/enable_mtls") == "true"
    assert json.loads(conf.get_json("transport/link/tls/connect_certificate")) == str(fc.members["f1"].cert)
    assert conf.get_json("access_control/enabled") == "true"
    with pytest.raises(ValueError, match="members"):
        zenoh_config(_tls_cfg(fc, "f1", "tls/127.0.0.1:0"))


# ----------------------------------------------------------------------------------------------------
# attacks with real sessions


@pytest.mark.slow
def test_strangers_without_a_fleet_certificate_cannot_connect_or_change_anything(procs, certs):
    """Plain TCP, TLS without a client certificate, and a certificate of another CA: none of them links
    to a member, so they see no key or token, and their forged leader token, landing state and plan never
    reach the member, which keeps flying on the genuine leader's data."""
    fc, other = certs
    port = free_tcp_port()
    ep = f"tls/127.0.0.1:{port}"
    with ZenohBus(FLEET, "f2", _tls_cfg(fc, "f2", ep), members=MEMBERS) as bus:
        _member_peer(procs, fc, "leader", ep)
        assert bus.wait_for(lambda b: b.last_received("leader", Kind.PLAN) is not None, 20.0)
        o = other.members["f1"]
        attackers = [
            _attacker(procs, "plain", "--connect", f"tcp/127.0.0.1:{port}", "--target", "leader", "--own", "rogue"),
            _attacker(procs, "no_cert", "--connect", ep, "--ca-only", str(fc.ca), "--target", "leader",
                      "--own", "rogue"),
            _attacker(procs, "other_ca", "--connect", ep, "--tls", str(other.ca), str(o.cert), str(o.key),
                      "--target", "leader", "--own", "f1"),
        ]
        results = [_result(p) for p in attackers]
        for r in results:
            assert r == {"seen": [], "tokens": []}, r   # it saw nothing of the fleet
        assert bus.alive_peers() == {"leader"}         # no rogue/f1 token arrived
        assert bus.known_peers() == {"leader"}
        st = bus.peer_state("leader", time.monotonic(), 0.5)
        assert st is not None and st.phase is Phase.FORMATION and st.pos_ned_m[0] < 50.0
        assert bus.last_received("leader", Kind.PLAN).msg.seq != 999
        assert bus.stats.dropped_replayed == 0 and bus.stats.callback_errors == 0


@pytest.mark.slow
def test_a_member_cannot_publish_on_another_members_keys_nor_keep_a_dead_leader_alive(procs, certs):
    """f1 holds a genuine fleet certificate: its own state reaches f2, but its forged leader state
    (phase LANDING), plan, status and leader liveliness token are refused by f2's access control, and
    when the real leader dies f2 sees it gone at once despite f1's forged token."""
    fc, _ = certs
    port = free_tcp_port()
    ep = f"tls/127.0.0.1:{port}"
    with ZenohBus(FLEET, "f2", _tls_cfg(fc, "f2", ep), members=MEMBERS) as bus:
        leader = _member_peer(procs, fc, "leader", ep)
        assert bus.wait_for(lambda b: b.last_received("leader", Kind.PLAN) is not None, 20.0)
        m = fc.members["f1"]
        att = _attacker(procs, "f1_forger", "--connect", ep, "--tls", str(fc.ca), str(m.cert), str(m.key),
                        "--target", "leader", "--own", "f1", "--duration", "3")
        assert bus.wait_for(lambda b: b.last_received("f1", Kind.STATE) is not None, 15.0), att.log_path.read_text()
        # its own token is allowed (its state can arrive before the token does)
        assert bus.wait_for(lambda b: "f1" in b.alive_peers(), 5.0), att.log_path.read_text()
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:  # while the forgeries flow, the leader's data stays genuine
            st = bus.last_received("leader", Kind.STATE).msg
            assert st.phase is Phase.FORMATION and st.mode is FlightMode.OFFBOARD and st.pos_ned_m[0] < 50.0
            assert bus.last_received("leader", Kind.PLAN).msg.seq != 999
            assert bus.last_received("leader", Kind.STATUS) is None  # the demo leader sends none; forged ones die
            time.sleep(0.05)
        os.killpg(leader.pid, signal.SIGKILL)
        # gone within a few leases (500 ms; a loaded machine may take more than one): f1's forged token,
        # declared all along, would keep it alive for good
        assert bus.wait_for(lambda b: "leader" not in b.alive_peers(), 2.0)
        assert att.poll() is None  # the forger is still connected and still declaring leader/alive
        time.sleep(0.5)
        assert "leader" not in bus.alive_peers()
        assert bus.peer_state("leader", time.monotonic(), 10.0) is None
        r = _result(att)
        assert f"formation/{FLEET}/f2/alive" in r["tokens"]  # it really was linked to f2
        assert bus.stats.dropped_foreign == 0 and bus.stats.callback_errors == 0


@pytest.mark.slow
def test_the_monitor_certificate_reads_the_fleet_and_can_publish_nothing(procs, certs):
    fc, _ = certs
    port = free_tcp_port()
    ep = f"tls/127.0.0.1:{port}"
    with ZenohBus(FLEET, "f2", _tls_cfg(fc, "f2", ep), members=MEMBERS) as bus:
        _member_peer(procs, fc, "leader", ep)
        mon = fc.monitor
        att = _attacker(procs, "monitor_forger", "--connect", ep, "--tls", str(fc.ca), str(mon.cert), str(mon.key),
                        "--target", "leader", "--own", "f1", "--duration", "3")
        r = _result(att)
        assert f"formation/{FLEET}/leader/state" in r["seen"]        # it reads
        assert f"formation/{FLEET}/f2/alive" in r["tokens"]
        assert bus.last_received("f1", Kind.STATE) is None           # it writes nothing, not even "its own"
        assert "f1" not in bus.alive_peers()
        assert bus.last_received("leader", Kind.STATE).msg.phase is Phase.FORMATION


def _plain(port: int, listen: bool) -> ZenohConfig:
    ep = f"tcp/127.0.0.1:{port}"
    return (ZenohConfig(listen=(ep,), lease_ms=500) if listen
            else ZenohConfig(listen=("tcp/127.0.0.1:0",), connect=(ep,), lease_ms=500))


@pytest.mark.slow
def test_replayed_and_far_future_messages_are_dropped_and_counted(procs, caplog):
    """Without TLS (where a stranger can record and re-send): recorded leader payloads sent again are
    dropped as replayed, a far-future one as out of range; the genuine stream keeps being accepted; the
    counters are logged (rate-limited) and once more when the bus closes."""
    import logging

    caplog.set_level(logging.WARNING, logger="companion.onboard.bus")
    port = free_tcp_port()
    now_v = [time.time()]
    with ZenohBus(FLEET, "f2", _plain(port, True), members=MEMBERS, vehicle_time=lambda: now_v[0]) as bus, \
            zenoh.open(zenoh_config(_plain(port, False))) as raw:
        recorded: list[bytes] = []
        raw.declare_subscriber(key(FLEET, "leader", Kind.STATE), lambda s: recorded.append(s.payload.to_bytes()))
        with ZenohBus(FLEET, "leader", _plain(port, False), members=MEMBERS) as leader:
            assert bus.wait_for(lambda b: "leader" in b.alive_peers(), 10.0)
            t0 = time.time()
            for i in range(20):
                leader.publish_state(StateMsg("leader", t0 + 0.01 * i, (float(i), 0.0, -2.0), (0.0, 0.0, 0.0), 0.0,
                                              Role.LEADER, FlightMode.OFFBOARD, True, Phase.FORMATION))
                time.sleep(0.01)
            assert bus.wait_for(lambda b: b.stats.accepted >= 20, 5.0) and len(recorded) >= 20
            last = bus.last_received("leader", Kind.STATE).msg
            assert last.pos_ned_m[0] == 19.0 and last.pub_seq == 20
            for payload in recorded[:10]:
                raw.put(key(FLEET, "leader", Kind.STATE), payload)      # replay of old messages
            future = StateMsg("leader", now_v[0] + 30.0, (99.0, 0.0, -2.0), (0.0, 0.0, 0.0), 0.0, Role.LEADER,
                              FlightMode.LAND, True, Phase.LANDING)
            raw.put(key(FLEET, "leader", Kind.STATE), future.encode(pub_seq=1_000_000))
            raw.put(key(FLEET, "rogue", Kind.STATE), future.encode(pub_seq=1))  # not a member
            assert bus.wait_for(lambda b: b.stats.dropped_replayed >= 10 and b.stats.dropped_future >= 1
                                and b.stats.dropped_foreign + b.stats.dropped_unauthenticated >= 1, 5.0), bus.stats
            assert bus.last_received("leader", Kind.STATE).msg == last   # nothing changed
            assert bus.drop_counts()["zenoh_replayed"] >= 10 and bus.drop_counts()["zenoh_future"] == 1
            assert bus.drop_counts()["zenoh_unauthenticated"] == 1
            leader.publish_state(StateMsg("leader", time.time(), (20.0, 0.0, -2.0), (0.0, 0.0, 0.0), 0.0, Role.LEADER,
                                          FlightMode.OFFBOARD, True, Phase.FORMATION))
            assert bus.wait_for(lambda b: b.last_received("leader", Kind.STATE).msg.pos_ned_m[0] == 20.0, 5.0)
        # the leader's session ended: a restarted leader counts from 1 again and is accepted
        assert bus.wait_for(lambda b: "leader" not in b.alive_peers(), 5.0)
        with ZenohBus(FLEET, "leader", _plain(port, False), members=MEMBERS) as leader2:
            assert bus.wait_for(lambda b: "leader" in b.alive_peers(), 10.0)
            msg = StateMsg("leader", time.time(), (21.0, 0.0, -2.0), (0.0, 0.0, 0.0), 0.0, Role.LEADER,
                           FlightMode.OFFBOARD, True, Phase.FORMATION)
            ok = bus.wait_for(lambda b: (leader2.publish_state(msg),
                                         b.last_received("leader", Kind.STATE).msg.pos_ned_m[0] == 21.0)[1], 5.0)
            assert ok and bus.last_received("leader", Kind.STATE).msg.pub_seq <= 5
        assert bus.stats.callback_errors == 0
    summaries = [r.getMessage() for r in caplog.records if "dropped input" in r.getMessage()]
    assert summaries and "bus tsec/f2" in summaries[-1] and "unauthenticated 1" in summaries[-1]
    assert "future 1" in summaries[-1] and len(summaries) <= 3   # first drop, then at most every 10 s, close


@pytest.mark.slow
def test_a_secure_fleet_peer_in_another_process_links_and_delivers(procs, certs):
    """The positive case across processes: members with TLS + access control exchange state and plans."""
    fc, _ = certs
    port = free_tcp_port()
    ep = f"tls/127.0.0.1:{port}"
    with ZenohBus(FLEET, "f2", _tls_cfg(fc, "f2", ep), members=MEMBERS) as bus:
        p = _member_peer(procs, fc, "f1", ep)
        assert bus.wait_for(lambda b: b.last_received("f1", Kind.PLAN) is not None, 20.0), p.log_path.read_text()
        assert bus.wait_for(lambda b: "f1" in b.alive_peers(), 5.0)   # its token may come after its data
        assert bus.stats.dropped_malformed == 0 and bus.stats.dropped_replayed == 0


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
