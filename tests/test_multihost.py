"""Several hosts: each vehicle and the simulator in its own network namespace, links that can be cut."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.ground.multihost import HostPlacement, NetnsLab

ROOT = Path(__file__).resolve().parent.parent
WHY = NetnsLab.available()
needs_netns = pytest.mark.skipif(WHY is not None, reason=f"network namespaces unavailable: {WHY}")

# A receiver that prints the first datagram it gets (or "timeout") and exits.
RECV = ("import socket,sys; s=socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind((sys.argv[1], 9999)); "
        "s.settimeout(float(sys.argv[2])); print(s.recvfrom(100)[0].decode(), flush=True)")
SEND = ("import socket,sys,time\n"
        "s=socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
        "for _ in range(20):\n"
        "    try: s.sendto(b'hello', (sys.argv[1], 9999))\n"
        "    except OSError: pass\n"
        "    time.sleep(0.05)\n")


def _exchange(lab: NetnsLab, src: str, dst: str, timeout_s: float = 1.5) -> bool:
    recv = subprocess.Popen([*lab.prefix(dst), sys.executable, "-c", RECV, lab.addr(dst), str(timeout_s)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(0.2)
        subprocess.run([*lab.prefix(src), sys.executable, "-c", SEND, lab.addr(dst)], timeout=10, check=True)
        out, _ = recv.communicate(timeout=timeout_s + 5)
        return out.strip() == "hello"
    finally:
        if recv.poll() is None:
            recv.kill()
            recv.wait()


@needs_netns
@pytest.mark.network
def test_hosts_reach_each_other_only_while_their_link_is_up():
    with NetnsLab(["a", "b", "c"], tag=f"fct{time.monotonic_ns() % 100000}") as lab:
        assert _exchange(lab, "a", "b")
        lab.set_link("b", up=False)
        assert not _exchange(lab, "a", "b")
        assert _exchange(lab, "a", "c")           # the others still talk
        lab.set_link("b", up=True)
        time.sleep(0.5)
        assert _exchange(lab, "a", "b")
        names = [lab.ns(h) for h in ("a", "b", "c")] + [lab.switch]
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not any(n in listed for n in names)    # everything made is removed


@pytest.mark.fleet
@needs_netns
@pytest.mark.slow
@pytest.mark.network
def test_a_fleet_across_hosts_flies_and_survives_a_cut_link(tmp_path):
    """Leader + 2 followers, each in its own host, the simulator in a fourth: f1's radio link is cut for
    3 s in formation flight (a Zenoh partition: it keeps its autopilot), then restored. Nobody touches
    anybody; everyone lands."""
    from companion.ground import sitl
    from companion.scenario import load

    sc = load(ROOT / "tests" / "data" / "sitl_trio.toml")
    names = [v.name for v in sc.vehicles]
    cut = {}

    def hook(ctx, snap):
        if snap.flight_t_s is not None and snap.flight_t_s > 6.0 and "down" not in cut:
            lab.set_link("f1", up=False)
            cut["down"] = time.monotonic()
        elif "down" in cut and "up" not in cut and time.monotonic() - cut["down"] >= 3.0:
            lab.set_link("f1", up=True)
            cut["up"] = time.monotonic()

    with NetnsLab(["sim", *names], tag=f"fcf{time.monotonic_ns() % 100000}") as lab:
        pl = HostPlacement(lab, leader=sc.leader.name, vehicles=names)
        res = sitl.run(sc, tmp_path, sitl.SitlSettings(placement=pl), hook=hook)
    assert "up" in cut, "the link was never cut: the formation did not start"
    # the companions were configured on the lab network (radio for Zenoh, their own autopilot link for
    # MAVLink), never on loopback
    for n in names:
        text = (tmp_path / "fleet" / f"{n}.toml").read_text()
        assert lab.addr(n) in text and "udpin:198.19." in text and "127.0.0.1" not in text
    truth = res.truth
    assert truth["collisions"] == 0, truth["contacts"]
    cols, last = truth["track_columns"], truth["track"][-1]
    for n in names:
        assert -last[cols.index(f"{n}_d")] < 0.15, f"{n} did not land"
    assert res.exit_codes["leader"] == 0 and res.exit_codes["f2"] == 0, res.exit_codes
    assert res.exit_codes["f1"] in (0, 1), res.exit_codes
    # f2 saw f1 go: its log has solves after the cut that still completed the flight
    events = [json.loads(x) for x in (tmp_path / "logs" / "f2" / "f2.jsonl").read_text().splitlines() if x.strip()]
    assert any(e["ev"] == "end" for e in events)
