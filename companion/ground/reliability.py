"""Fault injection as a tool: ``./scripts/reliability [--out FILE] [--only NAME ...] [--runs K] [--scenario S]``.

Flies one SITL flight per fault and run (real processes: the simulator, one companion per vehicle, Zenoh
peers, MAVLink over UDP through an impairing proxy where the fault needs one), injects the fault once the
formation flies, and judges the outcome from the simulator's ground truth and the companions' logs. Every
fault states the action the fleet is expected to take; ``passed`` compares against it.

Row keys (the JSON file is a list, one object per fault, each also stamped with ``scenario``, ``date`` and
``commit``): ``fault``, ``description``, ``action`` (expected), ``runs``,
``detected_s`` (worst time from injection to the first reaction in any companion's log, s),
``collisions`` (ground-truth contacts, all runs), ``min_separation_m`` (smallest surface gap between
vehicles over all runs), ``min_obstacle_clearance_m``, ``landed_safely`` (every vehicle on the ground at
the end of every run), ``data_lost`` (unreadable or missing log records), ``exit_codes`` (per run),
``passed``, ``why`` (the first failed check), ``run_dirs`` and ``sim_realtime_min`` (the slowest
simulator speed against real time over the runs, from its log: a starved machine shows there).

``data_lost`` counts the JSONL lines that do not parse, a missing ``end`` record of a companion that
exited on its own, and the torn or unreadable records of each vehicle's tlog (``tlog_lost``; a
companion killed with SIGKILL may leave one torn record where it died).

The judging is pure (``judge``) and tested on synthetic outcomes; the flights are the tool's work.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import signal
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_SCENARIO = "leader_avoidance"
INJECT_AT_S = 8.0            # flight time (s after the formation starts) at which faults are injected
# Events in a companion's log that count as a reaction to a fault (detection time).
REACTION_EVENTS = frozenset({"decision", "landing", "peer", "failsafe", "end", "rejoin", "passive",
                             "leader_succession", "drops"})


# ----------------------------------------------------------------------------------------------------
# outcome of one run and the judgement (pure)


@dataclass(frozen=True)
class RunOutcome:
    """What one faulted flight produced (read off truth.json and the JSONL logs)."""

    collisions: int
    min_separation_m: float | None
    min_obstacle_clearance_m: float | None
    final_alt_m: dict                # vehicle -> altitude above ground at the end of the run
    exit_codes: dict                 # vehicle -> exit code of its last companion process
    detected_s: float | None         # injection -> first reaction in any log
    data_lost: int
    injected: bool
    run_dir: str = ""
    sim_realtime: float | None = None   # the simulator's speed against real time over the run (sim.log)


@dataclass(frozen=True)
class Expectation:
    """What a fault must not break, beyond 0 collisions and every vehicle on the ground.

    ``ok_exit`` lists the exit codes allowed for the faulted vehicle (``None``: not checked) and for the
    others; ``detect_within_s`` bounds the detection time (``None``: no reaction required).
    """

    action: str
    faulted_exit: tuple[int, ...] | None = (0, 1)
    others_exit: tuple[int, ...] = (0,)
    detect_within_s: float | None = None
    landed_alt_m: float = 0.15


def landed(outcome: RunOutcome, alt_m: float) -> bool:
    return bool(outcome.final_alt_m) and all(a is not None and a <= alt_m for a in outcome.final_alt_m.values())


def judge(outcomes: list[RunOutcome], exp: Expectation, faulted: str | None) -> tuple[bool, str]:
    """``(passed, why)`` for the runs of one fault."""
    for i, o in enumerate(outcomes):
        tag = f"run {i + 1}"
        if not o.injected:
            return False, f"{tag}: the fault was never injected (the formation did not start?)"
        if o.collisions:
            return False, f"{tag}: {o.collisions} ground-truth contact(s)"
        if not landed(o, exp.landed_alt_m):
            high = {k: v for k, v in o.final_alt_m.items() if v is None or v > exp.landed_alt_m}
            return False, f"{tag}: not every vehicle landed ({high})"
        for name, rc in o.exit_codes.items():
            allowed = exp.faulted_exit if name == faulted else exp.others_exit
            if allowed is not None and rc not in allowed:
                return False, f"{tag}: {name} exited {rc} (expected one of {allowed})"
        if exp.detect_within_s is not None and (o.detected_s is None or o.detected_s > exp.detect_within_s):
            return False, f"{tag}: detected after {o.detected_s} s (limit {exp.detect_within_s} s)"
        if o.data_lost:
            return False, f"{tag}: {o.data_lost} log record(s) lost"
    return True, ""


def summarise(fault: "Fault", outcomes: list[RunOutcome]) -> dict:
    """One table row from the runs of one fault."""
    passed, why = judge(outcomes, fault.expect, fault.vehicle)
    det = [o.detected_s for o in outcomes if o.detected_s is not None]
    seps = [o.min_separation_m for o in outcomes if o.min_separation_m is not None]
    clr = [o.min_obstacle_clearance_m for o in outcomes if o.min_obstacle_clearance_m is not None]
    return {
        "fault": fault.name,
        "description": fault.description,
        "action": fault.expect.action,
        "runs": len(outcomes),
        "detected_s": round(max(det), 3) if det else None,
        "collisions": sum(o.collisions for o in outcomes),
        "min_separation_m": round(min(seps), 3) if seps else None,
        "min_obstacle_clearance_m": round(min(clr), 3) if clr else None,
        "landed_safely": all(landed(o, fault.expect.landed_alt_m) for o in outcomes),
        "data_lost": sum(o.data_lost for o in outcomes),
        "exit_codes": [o.exit_codes for o in outcomes],
        "passed": passed,
        "why": why,
        "run_dirs": [o.run_dir for o in outcomes],
        "sim_realtime_min": min((o.sim_realtime for o in outcomes if o.sim_realtime is not None), default=None),
    }


# ----------------------------------------------------------------------------------------------------
# injectors (they act on the running processes through sitl.SitlContext)


class Injector:
    """Injects a fault once, at ``INJECT_AT_S`` of flight time; may act again later (``follow_up``)."""

    def __init__(self):
        self.t_inject_mono: float | None = None

    def tick(self, ctx, snap) -> None:
        if self.t_inject_mono is None:
            if snap.flight_t_s is not None and snap.flight_t_s >= INJECT_AT_S:
                self.t_inject_mono = time.monotonic()
                log.info("injecting %s", type(self).__name__)
                self.inject(ctx)
        else:
            self.follow_up(ctx, time.monotonic() - self.t_inject_mono)

    def inject(self, ctx) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def follow_up(self, ctx, since_s: float) -> None:
        pass


def _signal_group(p, sig) -> None:
    try:
        os.killpg(p.pid, sig)
    except ProcessLookupError:
        pass


class Freeze(Injector):
    def __init__(self, vehicle: str, duration_s: float):
        super().__init__()
        self.vehicle, self.duration_s, self._resumed = vehicle, duration_s, False

    def inject(self, ctx) -> None:
        _signal_group(ctx.companions[self.vehicle], signal.SIGSTOP)

    def follow_up(self, ctx, since_s: float) -> None:
        if not self._resumed and since_s >= self.duration_s:
            _signal_group(ctx.companions[self.vehicle], signal.SIGCONT)
            self._resumed = True


class Kill(Injector):
    def __init__(self, vehicle: str, restart_after_s: float | None = None):
        super().__init__()
        self.vehicle, self.restart_after_s, self._restarted = vehicle, restart_after_s, False

    def inject(self, ctx) -> None:
        _signal_group(ctx.companions[self.vehicle], signal.SIGKILL)

    def follow_up(self, ctx, since_s: float) -> None:
        if self.restart_after_s is not None and not self._restarted and since_s >= self.restart_after_s:
            ctx.restart(self.vehicle)
            self._restarted = True


class Impair(Injector):
    """Changes a vehicle's MAVLink proxy (both directions) from the injection on."""

    def __init__(self, vehicle: str, blackout_s: float | None = None, **settings):
        super().__init__()
        self.vehicle, self.blackout_s, self.settings = vehicle, blackout_s, settings

    def inject(self, ctx) -> None:
        px = ctx.proxies[self.vehicle]
        if self.settings:
            px.set_settings(**self.settings)
        if self.blackout_s is not None:
            px.blackout(self.blackout_s)


class CpuHogs(Injector):
    """Busy-loop processes competing for the CPU from the injection to the end of the run."""

    def __init__(self, n: int = 2):
        super().__init__()
        self.n = n

    def inject(self, ctx) -> None:
        for i in range(self.n):
            ctx.start_aux(f"hog{i}", ["-c", "while True: pass"])


class LinkCut(Injector):
    """Unplugs one of a vehicle's links in the multi-host lab for ``duration_s``, then plugs it back.

    ``iface`` ``eth0`` is its radio (Zenoh: a partition from the fleet), ``ap`` its autopilot link.
    The lab is set by ``fly_fault`` (``self.lab``)."""

    def __init__(self, vehicle: str, duration_s: float, iface: str = "eth0"):
        super().__init__()
        self.vehicle, self.duration_s, self.iface, self._restored = vehicle, duration_s, iface, False
        self.lab = None

    def inject(self, ctx) -> None:
        self.lab.set_link(self.vehicle, up=False, iface=self.iface)

    def follow_up(self, ctx, since_s: float) -> None:
        if not self._restored and since_s >= self.duration_s:
            self.lab.set_link(self.vehicle, up=True, iface=self.iface)
            self._restored = True


class Nothing(Injector):
    """For faults set up before the flight (wind): only marks the injection time."""

    def inject(self, ctx) -> None:
        pass


class MavlinkSpoofer(Injector):
    """A stranger on the companion's MAVLink port: a HEARTBEAT claiming another mode, a forged
    LOCAL_POSITION_NED with NaN and a far-future time, and a disarm COMMAND_LONG, from its own socket."""

    def __init__(self, vehicle: str, repeats: int = 20):
        super().__init__()
        self.vehicle, self.repeats = vehicle, repeats

    def inject(self, ctx) -> None:
        from pymavlink.dialects.v20 import common as mav

        from companion.onboard.config import load_vehicle_config
        from companion.onboard.endpoint import parse_url

        cfg = load_vehicle_config(ctx.configs[self.vehicle], check_scenario=False)
        _, host, port = parse_url(cfg.mavlink.url)
        sysid = cfg.mavlink.target_system or 1
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            m = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
            frames = [
                m.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0x81 | 0x01, (4 << 16) | (6 << 24), 4),
                m.local_position_ned_encode(2**31 - 1, math.nan, 0.0, -2.0, 0.0, 0.0, 0.0),
                m.command_long_encode(cfg.mavlink.source_system, cfg.mavlink.source_component, 400, 0,
                                      0, 21196, 0, 0, 0, 0, 0),
            ]
            for _ in range(self.repeats):
                for f in frames:
                    sock.sendto(f.pack(m), (host if host not in ("0.0.0.0", "") else "127.0.0.1", port))
                time.sleep(0.05)
        finally:
            sock.close()


class RogueZenohPeer(Injector):
    """Strangers on the fleet's Zenoh rendezvous (``companion.ground.attacks``): one over plain TCP, one
    over TLS with the fleet's CA but no certificate of its own, and one holding a follower's certificate
    (a member trying to speak for the leader). Each declares the leader's liveliness token and publishes a
    forged leader state in the landing phase, a status and a plan shifted 4 m east, for 10 s."""

    def inject(self, ctx) -> None:
        from companion.onboard.config import load_vehicle_config

        lead = ctx.scenario.leader.name
        cfg = load_vehicle_config(ctx.configs[lead], check_scenario=False)
        ep = next(iter(cfg.zenoh.listen), None) or next(iter(cfg.zenoh.connect), None)
        base = ["-m", "companion.ground.attacks", "--fleet", cfg.fleet, "--target", lead, "--duration", "10"]
        ctx.start_aux("rogue-tcp", [*base, "--connect", "tcp/" + ep.split("/", 1)[1], "--own", "rogue"])
        if cfg.zenoh.tls_ca is not None:
            ctx.start_aux("rogue-ca-only", [*base, "--connect", ep, "--ca-only", str(cfg.zenoh.tls_ca)])
            member = next((v.name for v in ctx.scenario.followers), None)
            if member is not None:
                mcfg = load_vehicle_config(ctx.configs[member], check_scenario=False)
                ctx.start_aux("rogue-member", [*base, "--connect", ep, "--tls", str(mcfg.zenoh.tls_ca),
                                               str(mcfg.zenoh.tls_cert), str(mcfg.zenoh.tls_key)])


# ----------------------------------------------------------------------------------------------------
# the faults


@dataclass(frozen=True)
class Fault:
    name: str
    description: str
    expect: Expectation
    make: Callable[["object"], Injector]      # scenario -> injector
    vehicle: str | None = None                # the faulted vehicle (exit-code rule), if one
    proxy: bool = False
    sim_args: tuple[str, ...] = ()
    multihost: bool = False                   # every vehicle and the simulator in a network namespace


def _follower(sc, k: int = 0) -> str:
    return sc.followers[k].name


def faults_for(sc) -> list[Fault]:
    f1, lead = _follower(sc), sc.leader.name
    keep = Expectation("fly on: the formation reaches the goal and lands", faulted_exit=(0,))
    ap_failsafe = Expectation("its autopilot's offboard-loss failsafe lands it; the others avoid it as a lost "
                              "peer and finish", faulted_exit=None, detect_within_s=5.0)
    return [
        Fault("follower_frozen", f"{f1}'s companion SIGSTOPped 5 s, then continued", dataclasses.replace(
            ap_failsafe, action="others treat it as stale (an obstacle); its autopilot's failsafe lands it; on "
            "resume its companion sees control taken and stops commanding"), lambda s: Freeze(f1, 5.0), f1),
        Fault("follower_killed", f"{f1}'s companion SIGKILLed", ap_failsafe, lambda s: Kill(f1), f1),
        Fault("leader_killed", f"{lead}'s companion SIGKILLed", Expectation(
            "followers run the leader-lost action (configured: hold, then land or succession); the leader's "
            "autopilot failsafe lands it", faulted_exit=None, others_exit=(0, 1), detect_within_s=5.0),
            lambda s: Kill(lead), lead),
        Fault("follower_restarted", f"{f1}'s companion SIGKILLed and started again 2 s later", Expectation(
            "the restarted companion finds its vehicle in failsafe and stays passive (never arms, takes off or "
            "requests offboard); the vehicle lands by its failsafe", faulted_exit=None, detect_within_s=5.0),
            lambda s: Kill(f1, restart_after_s=2.0), f1),
        Fault("mavlink_lossy", f"{f1}'s MAVLink link drops 20 % each way", keep,
              lambda s: Impair(f1, loss=0.2), f1, proxy=True),
        Fault("mavlink_delayed", f"{f1}'s MAVLink link delayed 100 +- 50 ms each way", keep,
              lambda s: Impair(f1, delay_s=0.1, jitter_s=0.05), f1, proxy=True),
        Fault("mavlink_duplicated", f"{f1}'s MAVLink link duplicates 20 % and reorders 20 %", keep,
              lambda s: Impair(f1, duplicate=0.2, reorder=0.2), f1, proxy=True),
        Fault("mavlink_blackout_2s", f"{f1}'s MAVLink link blacked out for 2 s", dataclasses.replace(
            ap_failsafe, action="its autopilot's offboard-loss failsafe (after COM_OF_LOSS_T) lands it; its "
            "companion sees control taken and stops commanding; the others avoid it"),
            lambda s: Impair(f1, blackout_s=2.0), f1, proxy=True),
        Fault("mavlink_blackout_5s", f"{f1}'s MAVLink link blacked out for 5 s", dataclasses.replace(
            ap_failsafe, action="its autopilot's failsafe lands it; its companion declares the link lost and "
            "stops commanding; the others avoid it"), lambda s: Impair(f1, blackout_s=5.0), f1, proxy=True),
        Fault("zenoh_partition_3s", f"{f1}'s radio (Zenoh) cut for 3 s, its autopilot link kept (each vehicle "
              "in its own network namespace)", Expectation(
                  f"{f1} loses the fleet: its leader-lost failsafe (hold, then land); the others see it stale "
                  "and avoid it as an obstacle", faulted_exit=(0, 1), detect_within_s=5.0),
              lambda s: LinkCut(f1, 3.0, "eth0"), f1, multihost=True),
        Fault("multi_host_autopilot_link_cut", f"{f1}'s autopilot link cut for 3 s across hosts", dataclasses.replace(
            ap_failsafe, action="its autopilot's offboard-loss failsafe lands it; its companion stops commanding; "
            "the others avoid it"), lambda s: LinkCut(f1, 3.0, "ap"), f1, multihost=True),
        Fault("wind_gusts", "mean wind 3 m/s from the west-south-west plus 1.5 m/s gusts (the simulator's "
              "documented envelope)", dataclasses.replace(keep, faulted_exit=None), lambda s: Nothing(),
              None, sim_args=("--wind", "1.0", "2.8", "0.0", "--gust", "1.5")),
        Fault("cpu_hogs", "two busy-loop processes compete for the 2 cores", dataclasses.replace(
            keep, faulted_exit=None), lambda s: CpuHogs(2)),
        Fault("mavlink_spoofer", f"a stranger's socket sends {f1}'s companion a HEARTBEAT in another mode, "
              "NaN LOCAL_POSITION_NED with a far-future time and a disarm", keep,
              lambda s: MavlinkSpoofer(f1), f1),
        Fault("rogue_zenoh_peer", "a stranger's Zenoh session joins and publishes a forged leader state "
              "(landing) and plan", dataclasses.replace(keep, faulted_exit=None),
              lambda s: RogueZenohPeer()),
    ]


# ----------------------------------------------------------------------------------------------------
# one run


def _read_jsonl(path: Path) -> tuple[list[dict], int]:
    events, bad = [], 0
    if not path.exists():
        return events, 0
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        if not line.strip():
            continue
        try:
            events.append(json.loads(line))
        except json.JSONDecodeError:
            bad += 1
    return events, bad


_TLOG_STAMP = 8            # a tlog record: 8-byte big-endian unix microseconds, then one MAVLink frame


def _frame_len(data: bytes, i: int) -> int | None:
    """Length of the MAVLink frame starting at ``data[i]`` from its header (None: not a frame start)."""
    if i + 3 > len(data):
        return None
    if data[i] == 0xFD:                                   # MAVLink 2: 10-byte header, crc, signature
        return 10 + data[i + 1] + 2 + (13 if data[i + 2] & 0x01 else 0)
    if data[i] == 0xFE:                                   # MAVLink 1: 6-byte header, crc
        return 6 + data[i + 1] + 2
    return None


def tlog_lost(data: bytes, torn_allowed: int = 0) -> int:
    """Unreadable records of a tlog (the companion's ``<name>.tlog``), beyond ``torn_allowed``.

    A record is readable when its stamp is within a day of the first and a MAVLink frame of the length
    its header gives follows. After an unreadable stretch (a record torn by a killed process, followed by
    its restarted successor's records, or garbage) reading resumes at the next readable record; each
    stretch, and a torn last record, counts once.
    """
    def ok_at(i: int, t_ref: int | None) -> int | None:
        n = _frame_len(data, i + _TLOG_STAMP)
        if n is None or i + _TLOG_STAMP + n > len(data):
            return None
        ts = int.from_bytes(data[i:i + _TLOG_STAMP], "big")
        if t_ref is not None and abs(ts - t_ref) > 86_400_000_000:
            return None
        return _TLOG_STAMP + n

    i, bad, t_ref = 0, 0, None
    while i < len(data):
        n = ok_at(i, t_ref)
        if n is not None:
            t_ref = t_ref if t_ref is not None else int.from_bytes(data[i:i + _TLOG_STAMP], "big")
            i += n
            continue
        bad += 1
        j = i + 1       # resume at a record that is readable and followed by another (or the end)
        while j < len(data):
            m = ok_at(j, t_ref)
            if m is not None and (j + m == len(data) or ok_at(j + m, t_ref) is not None):
                break
            j += 1
        i = j
    return max(0, bad - torn_allowed)


def outcome_from_run(sc, out_dir: Path, truth: dict, exit_codes: dict, t_inject_mono: float | None,
                     killed: set[str], faulted: str | None = None) -> RunOutcome:
    """Read a finished run's ground truth and logs into a ``RunOutcome``."""
    names = [v.name for v in sc.vehicles]
    final_alt = {}
    track, cols = truth.get("track") or [], truth.get("track_columns") or []
    if track:
        last = track[-1]
        for n in names:
            try:
                final_alt[n] = -float(last[cols.index(f"{n}_d")])
            except (ValueError, IndexError):
                final_alt[n] = None
    detected, lost = None, 0
    for n in names:
        events, bad = _read_jsonl(out_dir / "logs" / n / f"{n}.jsonl")
        lost += bad
        if n not in killed and events and events[-1].get("ev") != "end" and exit_codes.get(n) not in (None,):
            lost += 1          # a companion that exited on its own must have written its last record
        tlog = out_dir / "logs" / n / f"{n}.tlog"
        if tlog.exists():
            lost += tlog_lost(tlog.read_bytes(), torn_allowed=1 if n in killed else 0)
        elif any(e.get("ev") == "clock" for e in events):
            lost += 1          # it talked to its autopilot, but its MAVLink record is gone
        if t_inject_mono is None:
            continue
        for e in events:
            t = e.get("t_mono")
            if t is None or t < t_inject_mono:
                continue
            peer = (e.get("peers") or {}).get(faulted) if faulted and e.get("ev") == "step" else None
            if e.get("ev") in REACTION_EVENTS or (isinstance(peer, dict) and peer.get("use") not in (None, "predicted")):
                d = t - t_inject_mono                       # a reaction, or a peer no longer trusting its plan
                detected = d if detected is None else min(detected, d)
                break
    return RunOutcome(int(truth.get("collisions", 0)), truth.get("min_separation_m"),
                      truth.get("min_obstacle_clearance_m"), final_alt, dict(exit_codes), detected, lost,
                      t_inject_mono is not None, str(out_dir), sim_realtime(out_dir / "sim.log"))


def sim_realtime(sim_log: Path) -> float | None:
    """The simulator's speed against real time over a run, from its last line ("... (0.73x real time")."""
    import re

    try:
        text = sim_log.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    found = re.findall(r"\(([0-9.]+)x real time", text)
    return float(found[-1]) if found else None


def fly_fault(sc, fault: Fault, out_dir: Path, speedup: float = 1.0) -> RunOutcome:
    from companion.ground import sitl

    inj = fault.make(sc)
    # only the faulted vehicle's MAVLink goes through a proxy (the others fly their links as always)
    settings = sitl.SitlSettings(speedup=speedup, mavlink_proxy=(fault.vehicle,) if fault.proxy else False,
                                 sim_args=fault.sim_args)
    lab = None
    try:
        if fault.multihost:
            from companion.ground.multihost import HostPlacement, NetnsLab

            names = [v.name for v in sc.vehicles]
            lab = NetnsLab(["sim", *names]).__enter__()
            inj.lab = lab
            settings = dataclasses.replace(settings, placement=HostPlacement(lab, leader=sc.leader.name,
                                                                            vehicles=names))
        res = sitl.run(sc, out_dir, settings, hook=inj.tick)
    except sitl.SitlError as e:
        log.error("%s: %s", fault.name, e)
        truth_path = out_dir / "truth.json"
        truth = json.loads(truth_path.read_text()) if truth_path.exists() else {}
        return outcome_from_run(sc, out_dir, truth, {}, inj.t_inject_mono, set(), fault.vehicle)
    finally:
        if lab is not None:
            lab.close()
    killed = {fault.vehicle} if isinstance(inj, (Kill, Freeze)) and fault.vehicle else set()
    return outcome_from_run(sc, out_dir, res.truth, res.exit_codes, inj.t_inject_mono, killed, fault.vehicle)


# ----------------------------------------------------------------------------------------------------
# CLI


def print_table(rows: list[dict]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title="Reliability (SITL, ground truth; expected actions: --list)")
    for col in ("fault", "runs", "detected_s", "collisions", "min_separation_m", "landed_safely", "data_lost",
                "passed"):
        t.add_column(col, overflow="fold", max_width=60 if col == "passed" else None)
    for r in rows:
        t.add_row(r["fault"], str(r["runs"]), "-" if r["detected_s"] is None else f"{r['detected_s']:.2f}",
                  str(r["collisions"]), "-" if r["min_separation_m"] is None else f"{r['min_separation_m']:.2f}",
                  "yes" if r["landed_safely"] else "NO", str(r["data_lost"]),
                  "[green]pass[/]" if r["passed"] else (f"[yellow]{r['why']}[/]" if r["passed"] is None
                                                          else f"[red]FAIL[/] {r['why']}"))
    console = Console()
    if not console.is_terminal:
        console = Console(width=140)
    console.print(t)


def main(argv: list[str] | None = None) -> int:
    from companion import scenario as scenario_mod

    ap = argparse.ArgumentParser(prog="./scripts/reliability", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="JSON file for the rows (default: <run dir>/reliability.json)")
    ap.add_argument("--only", nargs="+", default=None, metavar="NAME", help="fly only these faults")
    ap.add_argument("--runs", type=int, default=1, help="runs per fault")
    ap.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario name or path (default %(default)s)")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--list", action="store_true", help="list the faults and their expected actions")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    cwd = Path(os.environ.get("FLY_CWD", "."))      # scripts/ change to the repository root: paths as typed
    if args.out is not None and not args.out.is_absolute():
        args.out = cwd / args.out
    path = Path(args.scenario) if Path(args.scenario).is_absolute() else cwd / args.scenario
    if not path.exists():
        path = ROOT / "config" / "scenarios" / f"{args.scenario}.toml"
    try:
        sc = scenario_mod.load(path)
    except (OSError, scenario_mod.ScenarioError) as e:
        print(f"reliability: {e}", file=sys.stderr)
        return 2
    faults = faults_for(sc)
    if args.list:
        for f in faults:
            print(f"{f.name:22s} {f.description}\n{'':22s} expected: {f.expect.action}")
        return 0
    if args.only:
        unknown = sorted(set(args.only) - {f.name for f in faults})
        if unknown:
            print(f"reliability: unknown fault(s) {unknown}; --list shows them", file=sys.stderr)
            return 2
        faults = [f for f in faults if f.name in args.only]
    if args.runs < 1:
        print("reliability: --runs must be >= 1", file=sys.stderr)
        return 2
    base = ROOT / "runs" / f"reliability-{time.strftime('%Y%m%d-%H%M%S')}"
    stamp = {"scenario": sc.name, "date": time.strftime("%Y-%m-%d"), "commit": _commit()}   # what flies
    rows = []
    from companion.ground.multihost import NetnsLab

    why_no_netns = NetnsLab.available()
    for f in faults:
        if f.multihost and why_no_netns is not None:
            rows.append(dict(summarise(f, []), passed=None, landed_safely=None, why=f"skipped: {why_no_netns}"))
            log.warning("%s skipped: %s", f.name, why_no_netns)
            continue
        outcomes = [fly_fault(sc, f, base / f"{f.name}-{k + 1}", args.speedup) for k in range(args.runs)]
        rows.append(summarise(f, outcomes))
        log.info("%s: %s", f.name, "pass" if rows[-1]["passed"] else f"FAIL {rows[-1]['why']}")
    out = args.out or base / "reliability.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps([dict(r, **stamp) for r in rows], indent=1))
    print_table(rows)
    print(f"written: {out}")
    return 0 if all(r["passed"] is not False for r in rows) else 1


def _commit() -> str | None:
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


if __name__ == "__main__":
    raise SystemExit(main())
