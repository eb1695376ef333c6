"""One SITL flight with real processes (simulator, three companions, real UDP MAVLink and secure Zenoh)
in which, mid-flight:

- f1's companion is fuzzed: corrupt frames, random bytes and NaN/inf telemetry through the simulator's
  own link (injected into the MAVLink proxy between them, so they come from the address f1 pinned) and
  from a stranger's socket, and malformed payloads on the leader's keys from a session holding the
  leader's certificate;
- f2's companion is killed with SIGKILL.

Asserted: f1 flies on and lands, every setpoint it sent (its tlog) is a finite unit quaternion with thrust
in 0..1 within its tilt limit, its drop counters show in its Zenoh status, its JSONL status events and
its ``end`` event; f2's ``.jsonl``, ``.log`` and ``.tlog`` each reach to within 1 s of the kill and parse
(pymavlink reads the tlog); every run folder holds what each vehicle decided and why (the ``step``,
``plan``, ``solve``, ``decision`` and ``landing`` events, tied together by their times).
"""
from __future__ import annotations

import datetime as dt
import json
import math
import os
import random
import re
import signal
import socket
import threading
import time
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"
FUZZ_AT_S, KILL_AT_S = 2.0, 5.0
N_EACH, FUZZ_MAX_S = 1200, 10.0     # datagrams each way (paced at ~500/s), at most this long


def _mavlink_garbage(rng: random.Random, n: int) -> list[bytes]:
    """Random bytes, bit-flipped, truncated and wrong-length frames, NaN/inf telemetry (all of them must
    be dropped; none is a plausible, correctly framed message)."""
    from pymavlink.dialects.v20 import common as mav

    enc = mav.MAVLink(None, srcSystem=2, srcComponent=1)
    frames = [bytes(m.pack(enc)) for m in (enc.local_position_ned_encode(1, 1, 2, -3, 0, 0, 0),
                                           enc.attitude_quaternion_encode(1, 1, 0, 0, 0, 0, 0, 0),
                                           enc.system_time_encode(int(time.time() * 1e6), 1))]
    bad = [math.nan, math.inf, -math.inf]
    out = []
    for k in range(n):
        f = bytearray(frames[k % len(frames)])
        how = k % 5
        if how == 0:
            out.append(bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 280))))
        elif how == 1:
            f[rng.randrange(10, len(f))] ^= 1 << rng.randrange(8)
            out.append(bytes(f))
        elif how == 2:
            out.append(bytes(f[:rng.randrange(1, len(f))]))
        elif how == 3:
            f[1] = rng.randrange(256)
            out.append(bytes(f))
        else:
            x = [0.0] * 6
            x[rng.randrange(6)] = rng.choice(bad)
            m = (enc.local_position_ned_encode(rng.getrandbits(32), *x) if k % 2 else
                 enc.attitude_quaternion_encode(rng.getrandbits(32), rng.choice(bad), 0, 0, 0, 0, 0, 0))
            out.append(bytes(m.pack(enc)))
    return out


def _zenoh_garbage(rng: random.Random, n: int) -> list[tuple[str, bytes]]:
    from companion.onboard import messages as M

    env = M._ENVELOPE.pack(M.MAGIC, M.VERSION, 3, 0, 6) + b"leader"
    out = []
    for k in range(n):
        how = k % 6
        if how == 0:
            out.append(("state", bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 200)))))
        elif how == 1:
            out.append(("plan", M._ENVELOPE.pack(M.MAGIC, M.VERSION + 1 + rng.randrange(5), 2, 1, 6) + b"leader"
                        + bytes(40)))
        elif how == 2:
            out.append(("status", env + b'{"t_s": NaN, "phase": "formation"}'))
        elif how == 3:
            out.append(("status", env + json.dumps({"t_s": "soon", "phase": 3, "drops": [1]}).encode()))
        elif how == 4:
            out.append(("state", M._ENVELOPE.pack(M.MAGIC, M.VERSION, 1, 1, 6) + b"leader"
                        + M._STATE_BODY.pack(1.7e9, math.nan, 0, 0, 0, 0, 0, 0, 0, 5, 1, 4)))
        else:
            out.append(("plan", bytes(rng.getrandbits(8) for _ in range(rng.randrange(5000, 70_000)))))
    return out


class _Injector:
    """What the hook does at the right flight times (the hook is called every 0.5 s by sitl.run)."""

    def __init__(self, out: Path):
        self.out = out
        self.fuzz_thread: threading.Thread | None = None
        self.t_kill: float | None = None
        self.statuses: list = []
        self.sent = {"pinned": 0, "foreign": 0, "zenoh": 0}
        self.errors: list[str] = []
        self._session = None
        self._stop = threading.Event()

    def __call__(self, ctx, snap) -> None:
        ft = snap.flight_t_s
        if ft is None:
            return
        if ft >= FUZZ_AT_S and self.fuzz_thread is None:
            self.fuzz_thread = threading.Thread(target=self._fuzz, args=(ctx,), daemon=True)
            self.fuzz_thread.start()
        if ft >= KILL_AT_S and self.t_kill is None:
            p = ctx.companions["f2"]
            self.t_kill = time.time()
            os.kill(p.pid, signal.SIGKILL)

    def _zenoh_session(self):
        import zenoh

        from companion.onboard.bus import zenoh_config
        from companion.onboard.config import ZenohConfig

        ep = re.search(r"--connect (\S+)", (self.out / "monitor.txt").read_text()).group(1)
        certs = self.out / "certs"
        cfg = ZenohConfig(listen=("tls/127.0.0.1:0",), connect=(ep,), lease_ms=1000, tls_ca=certs / "ca.pem",
                          tls_cert=certs / "leader.pem", tls_key=certs / "leader.key")
        return zenoh.open(zenoh_config(cfg))

    def _fuzz(self, ctx) -> None:
        try:
            import zenoh

            from companion.ground.netem import UP
            from companion.onboard.bus import key
            from companion.onboard.config import load_vehicle_config
            from companion.onboard.messages import StatusMsg, decode

            rng = random.Random(12)
            cfg = load_vehicle_config(ctx.configs["f1"], check_scenario=False)
            port = int(cfg.mavlink.url.rsplit(":", 1)[1])
            proxy = ctx.proxies["f1"]
            foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._session = s = self._zenoh_session()

            def on_status(sample):
                try:
                    m = decode(sample.payload.to_bytes())
                    if isinstance(m, StatusMsg):
                        self.statuses.append(m)
                except Exception as exc:  # noqa: BLE001
                    self.errors.append(repr(exc))
            s.declare_subscriber(key(cfg.fleet, "f1", "status"), on_status)
            mav_junk = _mavlink_garbage(rng, 600)
            z_junk = _zenoh_garbage(rng, 300)
            # the injector must not starve the fleet of CPU on a 2-core machine (the flood test in
            # test_fuzz_inputs.py is the fast one): lowest priority, ~500 datagrams/s each way
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
            t0 = time.monotonic()
            k = 0
            while (self.sent["pinned"] < N_EACH and time.monotonic() - t0 < FUZZ_MAX_S
                   and not self._stop.is_set()):
                for _ in range(5):
                    d = mav_junk[k % len(mav_junk)]
                    proxy.inject(d, UP)      # from the simulator's side: the address f1 pinned
                    self.sent["pinned"] += 1
                    foreign.sendto(d if k % 2 else mav_junk[(k + 1) % len(mav_junk)], ("127.0.0.1", port))
                    self.sent["foreign"] += 1
                    k += 1
                kind, payload = z_junk[k % len(z_junk)]
                s.put(key(cfg.fleet, "leader", kind), payload, congestion_control=zenoh.CongestionControl.BLOCK)
                self.sent["zenoh"] += 1
                time.sleep(0.01)
            foreign.close()
        except Exception as exc:  # noqa: BLE001 - reported by the test
            self.errors.append(repr(exc))

    def close(self) -> None:
        self._stop.set()
        if self.fuzz_thread is not None:
            self.fuzz_thread.join(10)
        if self._session is not None:
            time.sleep(0.5)
            self._session.close()


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    from companion import scenario
    from companion.ground import sitl

    out = tmp_path_factory.mktemp("logs_survive")
    sc = scenario.load(DATA / "sitl_trio.toml")
    inj = _Injector(out)
    # unsigned MAVLink so that the fuzz reaches the parser and the range checks (a signed link drops every
    # injected frame at the signature, before anything else: tests/test_service.py covers that)
    settings = sitl.SitlSettings(mavlink_proxy=True, mavlink_signing=False)
    try:
        run = sitl.run(sc, out, settings, hook=inj)
    finally:
        inj.close()
    return sc, run, inj, out


def _jsonl(path: Path) -> list[dict]:
    text = path.read_text()
    assert text.endswith("\n"), "the last record is cut"
    return [json.loads(line) for line in text.splitlines()]


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_a_fuzzed_companion_process_flies_on_sends_only_sane_setpoints_and_shows_its_counters(flight):
    from pymavlink import mavutil

    sc, run, inj, out = flight
    assert not inj.errors, inj.errors
    print("fuzz sent:", inj.sent)
    assert inj.sent["pinned"] == N_EACH and inj.sent["foreign"] == N_EACH and inj.sent["zenoh"] >= 200
    assert run.exit_codes["f1"] == 0 and run.exit_codes["leader"] == 0, run.exit_codes
    assert run.truth["collisions"] == 0
    ev = _jsonl(out / "logs" / "f1" / "f1.jsonl")
    # nothing in the input made f1 give up control or lose a thread; a late leader plan (the leader's
    # re-plan starved of CPU on a loaded 2-core machine) is a leader_lost hold, honest and recovered from
    fs = [e for e in ev if e["ev"] == "decision" and e["failsafe"] != "none"]
    print("f1 failsafe decisions:", [(e["failsafe"], e["reason"]) for e in fs])
    assert not [e for e in fs if e["failsafe"] not in ("leader_lost", "mpc_tail", "mpc_hover")], fs
    assert next(e for e in ev if e["ev"] == "landing")["normal"]
    assert not any(e["ev"] == "thread_failed" for e in ev)
    end = next(e for e in ev if e["ev"] == "end")
    md, zd = end["mavlink_drops"], end["zenoh_drops"]
    print("f1 end drops:", md, zd)
    assert md.get("rx_malformed", 0) >= 1000 and md.get("rx_foreign_endpoint", 0) >= 150, md   # 1/5 well-formed
    assert md.get("rx_range_nonfinite", 0) >= 100, md
    assert zd["zenoh_malformed"] >= 100 and zd["zenoh_replayed"] == 0, zd
    # the same counters were visible during the flight: f1's status on Zenoh and its JSONL status events
    last = inj.statuses[-1].drops_dict if inj.statuses else {}
    assert last.get("rx_malformed", 0) >= 100 and last.get("zenoh_malformed", 0) >= 50, last
    assert any(e["ev"] == "status" and e.get("drops", {}).get("rx_malformed", 0) > 0 for e in ev)
    # every setpoint f1 sent (its tlog records both directions)
    limit = math.radians(30.0) + math.radians(0.5)     # [limits] tilt_max_deg of the SITL fleet (default)
    mlog = mavutil.mavlink_connection(str(out / "logs" / "f1" / "f1.tlog"))
    n = 0
    while True:
        m = mlog.recv_match(type="SET_ATTITUDE_TARGET")
        if m is None:
            break
        q = [float(v) for v in m.q]
        assert all(math.isfinite(v) for v in (*q, m.thrust)), m
        assert abs(math.sqrt(sum(v * v for v in q)) - 1.0) < 1e-3 and 0.0 <= m.thrust <= 1.0, m
        assert math.acos(max(-1.0, min(1.0, 1 - 2 * (q[1] ** 2 + q[2] ** 2)))) <= limit, m
        n += 1
    print("f1 setpoints checked:", n)
    assert n >= 300                                    # 5 s of the 60 Hz stream at least


def _log_line_time(line: str) -> float:
    stamp = dt.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")   # logging's asctime, local time
    return time.mktime(stamp.timetuple()) + stamp.microsecond * 1e-6


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_a_companion_killed_with_sigkill_loses_at_most_the_last_second_of_each_log(flight):
    from pymavlink import mavutil

    sc, run, inj, out = flight
    assert inj.t_kill is not None and run.exit_codes["f2"] == -signal.SIGKILL, run.exit_codes
    d = out / "logs" / "f2"
    ev = _jsonl(d / "f2.jsonl")                                 # every line parses, the last one whole
    last_ev = ev[-1]["t_wall"]
    log_lines = (d / "f2.log").read_text().splitlines()
    last_log = _log_line_time(log_lines[-1])
    mlog = mavutil.mavlink_connection(str(d / "f2.tlog"))
    n_frames, last_tlog = 0, None
    while True:
        m = mlog.recv_msg()
        if m is None:
            break
        if m.get_type() != "BAD_DATA":
            n_frames += 1
            last_tlog = m._timestamp
    print(f"f2 killed at {inj.t_kill:.3f}: last JSONL {last_ev - inj.t_kill:+.3f} s, last .log line "
          f"{last_log - inj.t_kill:+.3f} s, last tlog frame {last_tlog - inj.t_kill:+.3f} s ({n_frames} frames)")
    for what, t in (("jsonl", last_ev), ("log", last_log), ("tlog", last_tlog)):
        assert inj.t_kill - 1.0 <= t <= inj.t_kill + 0.1, (what, t - inj.t_kill)
    assert n_frames > 1000
    assert not any(e["ev"] == "end" for e in ev)                # it really died without cleaning up


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_every_run_folder_holds_what_each_vehicle_decided_and_why(flight):
    from companion.onboard.events import traj_from_b64

    sc, run, inj, out = flight
    for v in sc.vehicles:
        ev = _jsonl(out / "logs" / v.name / f"{v.name}.jsonl")
        steps = [e for e in ev if e["ev"] == "step"]
        plans = [e for e in ev if e["ev"] == "plan"]
        solves = [e for e in ev if e["ev"] == "solve"]
        assert steps and plans and solves, v.name
        by_t = {}
        for s in steps:
            assert s["action"] and s["reason"] and isinstance(s["t_v"], float), s
            by_t.setdefault(s["t_plan"], []).append(s)
            if v.role.value == "follower":
                assert set(s["peers"]) == {o.name for o in sc.vehicles} - {v.name}, s
                uses = {p["use"] for p in s["peers"].values()}
                # null: this step solved nothing (e.g. holding because the leader is lost), so nobody was used
                assert uses <= ({"predicted", "stopped_obstacle", "unknown"} if s["solved"] else {None}), s
        seqs = [p["seq"] for p in plans]
        assert seqs == list(range(1, len(plans) + 1)), v.name
        for p in plans:
            assert p["why"] and isinstance(p["t_v"], float)
            traj_from_b64(p["traj"])                       # the plan itself, to be flown again
            if p["why"] != "initial":                      # every other plan came from a logged step
                assert any(s["new_plan"] for s in by_t.get(p["t_plan"], [])), p["seq"]
        for s in (s for s in solves if s["kind"] != "initial"):   # every re-plan solve belongs to a logged step
            assert s["status"] and s["solve_ms"] >= 0 and any(st["solved"] for st in by_t.get(s["t_v"], [])), s
        for s in (s for s in solves if s["kind"] != "non_solve"):   # each planner call timed around it
            assert 0.0 < s["cpu_ms"] <= s["wall_ms"] + 0.5 and s["solve_ms"] <= s["wall_ms"] + 0.5, s
        for d in (e for e in ev if e["ev"] == "decision"):
            assert d["reason"] and d["action"] and d["failsafe"], d
        if v.name != "f2":
            land = next(e for e in ev if e["ev"] == "landing")
            assert land["detail"] and land["detail"] != "ok", land
    # and the flight's metrics give them per vehicle (wall >> CPU would be the planner starved of a core)
    from companion.ground.report import compute_metrics

    m = compute_metrics(run.record)
    for v in sc.vehicles:
        wall, cpu = m["solve_wall_ms_by_vehicle"][v.name], m["solve_cpu_ms_by_vehicle"][v.name]
        assert wall["n"] == cpu["n"] > 0 and all(0.0 < cpu[k] <= wall[k] + 0.5 for k in ("p50", "p99", "max")), \
            (v.name, wall, cpu)
    # f1 saw f2 die: its steps show f2 leaving the predicted obstacles for a lost one's region
    f1 = [e for e in _jsonl(out / "logs" / "f1" / "f1.jsonl") if e["ev"] == "step"]
    assert any(s["peers"]["f2"]["use"] == "predicted" for s in f1)
    after = [s for s in f1 if s["t_wall"] >= inj.t_kill + 0.5 and s["solved"]]   # its token is gone at once
    assert after and all(s["peers"]["f2"]["use"] == "stopped_obstacle" and not s["peers"]["f2"]["alive"]
                         and s["n_regions"] > 0 for s in after), after[:2]
    leader = _jsonl(out / "logs" / "leader" / "leader.jsonl")
    assert next(e for e in leader if e["ev"] == "finish")["reason"] in ("reached", "time_limit")


@pytest.mark.network
def test_the_tlog_reaches_the_os_within_half_a_second_also_when_the_link_goes_quiet(tmp_path):
    """Read the tlog while the link is still open (what a SIGKILL would leave): the frames of the last
    0.5 s may be missing, older ones never, also after the autopilot fell silent."""
    from pymavlink import mavutil

    from companion.onboard.mavlink_link import TLOG_FLUSH_S, MavlinkLink
    from conftest import free_udp_ports
    from test_mavlink_link import FakeAutopilot

    def last_stamp(path: Path) -> float | None:
        m, t = mavutil.mavlink_connection(str(path)), None
        while (msg := m.recv_msg()) is not None:
            t = msg._timestamp
        m.close()
        return t

    port = free_udp_ports(1)[0]
    tlog = tmp_path / "x.tlog"
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", source_system=200, tlog_path=tlog)
    ap = FakeAutopilot(port)
    try:
        link.connect(3.0)
        time.sleep(TLOG_FLUSH_S + 0.1)
        for _ in range(6):                      # heartbeats at 5 Hz: one frame every 0.2 s
            time.sleep(0.3)
            now = time.time()                   # what is on disk now (reading the file takes time too)
            t = last_stamp(tlog)
            # the flush period, plus up to one heartbeat period since the last frame, plus 0.15 s of
            # scheduling on a loaded machine (0.77 s was seen with a fleet flying beside this test)
            assert t is not None and now - t <= TLOG_FLUSH_S + 0.2 + 0.15, now - t
        ap.close()                              # silence: the receive loop's timeout flushes the rest
        ap = None
        t_quiet = time.time()
        time.sleep(TLOG_FLUSH_S + 0.3)
        assert t_quiet - last_stamp(tlog) < 0.25
    finally:
        link.close()
        if ap is not None:
            ap.close()
