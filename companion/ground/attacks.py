"""An attacker's Zenoh session, for the security tests and the reliability tool (a separate process).

``python -m companion.ground.attacks --fleet F --connect EP --target leader [--tls CA CERT KEY | --ca-only CA]
[--own NAME] --duration S``

Opens a raw Zenoh peer session (multicast and shared memory off) with the given credentials (none, or
any certificate), subscribes to ``formation/<fleet>/**`` and its liveliness tokens, declares the
target's liveliness token, and for ``--duration`` seconds puts forged, well-formed messages on the
target's keys: a state with phase LANDING at (100, 100, -5), a status, and a plan 4 m east of nothing
in particular; with ``--own NAME`` also a genuine-looking state on its own keys (to prove the session
was linked at all). Prints one JSON line: the keys other nodes published and the tokens other nodes
declared, as it saw them.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import zenoh

from companion.core.elements import Element, Trajectory
from companion.onboard.messages import FlightMode, Phase, PlanMsg, StateMsg, StatusMsg
from companion.scenario import Role


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fleet", required=True)
    ap.add_argument("--connect", required=True)
    ap.add_argument("--target", required=True)
    ap.add_argument("--own")
    ap.add_argument("--tls", nargs=3, metavar=("CA", "CERT", "KEY"))
    ap.add_argument("--ca-only", help="TLS with this CA but no client certificate")
    ap.add_argument("--duration", type=float, default=2.0)
    args = ap.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    proto = args.connect.split("/", 1)[0]
    # a TLS listener needs a certificate: without one the attacker only dials out
    conf.insert_json5("listen/endpoints", json.dumps([] if args.ca_only else [f"{proto}/127.0.0.1:0"]))
    if args.tls:
        ca, cert, key = args.tls
        conf.insert_json5("transport/link/tls", json.dumps({
            "root_ca_certificate": ca, "listen_certificate": cert, "listen_private_key": key,
            "connect_certificate": cert, "connect_private_key": key, "enable_mtls": True}))
    elif args.ca_only:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(args.ca_only))
    root = f"formation/{args.fleet}"
    seen: set[str] = set()
    tokens: set[str] = set()
    t = args.target
    els = tuple(Element(1.0, 0.0, 0.0, 1.0) for _ in range(10))
    with zenoh.open(conf) as s:
        # only what came from other nodes (its own puts are delivered to itself too)
        s.declare_subscriber(f"{root}/**", lambda smp: seen.add(str(smp.key_expr)),
                             allowed_origin=zenoh.Locality.REMOTE)
        s.liveliness().declare_subscriber(f"{root}/*/alive", lambda smp: tokens.add(str(smp.key_expr)), history=True)
        # keep the tokens referenced: a dropped token object is undeclared
        held = [s.liveliness().declare_token(f"{root}/{t}/alive")]
        if args.own:
            held.append(s.liveliness().declare_token(f"{root}/{args.own}/alive"))
        end = time.monotonic() + args.duration
        n = 10_000_000  # a high publication number: must not lock the genuine sender out
        while time.monotonic() < end:
            n += 1
            now = time.time()
            state = StateMsg(t, now, (100.0, 100.0, -5.0), (0.0, 0.0, 0.0), 0.0, Role.LEADER, FlightMode.LAND, True,
                             Phase.LANDING)
            s.put(f"{root}/{t}/state", state.encode(pub_seq=n))
            s.put(f"{root}/{t}/status", StatusMsg(t, now, Phase.LANDING).encode(pub_seq=n))
            plan = PlanMsg.from_trajectory(t, now, 999, Trajectory(now, (0.0, 4.0, -2.5), 0.0, els))
            s.put(f"{root}/{t}/plan", plan.encode(pub_seq=n))
            if args.own:
                own = StateMsg(args.own, now, (1.0, 1.0, -1.0), (0.0, 0.0, 0.0), 0.0, Role.FOLLOWER,
                               FlightMode.OFFBOARD, True, Phase.FORMATION)
                s.put(f"{root}/{args.own}/state", own.encode(pub_seq=n))
            time.sleep(0.05)
    del held
    mine = {f"{root}/{t}/alive", f"{root}/{args.own}/alive"}
    print(json.dumps({"seen": sorted(seen), "tokens": sorted(tokens - mine)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
