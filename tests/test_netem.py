"""The impairing UDP proxy: pure decisions, then real datagrams through a real proxy on loopback."""
from __future__ import annotations

import json
import random
import socket
import subprocess
import sys
import time

import pytest

from companion.ground.netem import DOWN, UP, Impairment, ImpairmentSettings, UdpProxy, handle_command


def _deliveries(settings: ImpairmentSettings, n: int = 5000, seed: int = 1, spacing_s: float = 0.01):
    imp, rng = Impairment(settings), random.Random(seed)
    return [(i * spacing_s, imp.plan(i * spacing_s, rng)) for i in range(n)]


def test_loss_drops_about_the_configured_fraction():
    out = _deliveries(ImpairmentSettings(loss=0.2))
    lost = sum(1 for _, t in out if not t) / len(out)
    assert 0.17 < lost < 0.23


def test_delay_and_jitter_stay_within_bounds_and_never_deliver_early():
    out = _deliveries(ImpairmentSettings(delay_s=0.1, jitter_s=0.05))
    lags = [ts[0] - t for t, ts in out]
    assert min(lags) >= 0.05 - 1e-12 and max(lags) <= 0.15 + 1e-12
    assert 0.095 < sorted(lags)[len(lags) // 2] < 0.105


def test_jitter_larger_than_spacing_reorders():
    out = _deliveries(ImpairmentSettings(jitter_s=0.05), n=500)
    arrival = [ts[0] for _, ts in out]
    assert any(b < a for a, b in zip(arrival, arrival[1:]))


def test_duplicates_and_reorder_hold():
    out = _deliveries(ImpairmentSettings(duplicate=0.5, reorder=0.5, reorder_hold_s=0.03))
    dup = sum(1 for _, ts in out if len(ts) == 2) / len(out)
    held = sum(1 for t, ts in out if ts[0] - t > 0.02) / len(out)
    assert 0.45 < dup < 0.55 and 0.45 < held < 0.55


def test_blackout_drops_everything_until_it_ends():
    imp, rng = Impairment(ImpairmentSettings(), blackout_until_s=2.0), random.Random(0)
    assert all(imp.plan(t, rng) == [] for t in (0.0, 1.0, 1.999))
    assert imp.plan(2.0, rng) == [2.0]


def test_settings_are_validated():
    with pytest.raises(ValueError, match="loss"):
        ImpairmentSettings(loss=1.5)
    with pytest.raises(ValueError, match="delay_s"):
        ImpairmentSettings(delay_s=-1)


def _pair():
    """A 'vehicle' socket and a 'companion' socket on loopback, both with free ports."""
    veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    veh.bind(("127.0.0.1", 0))
    comp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    comp.bind(("127.0.0.1", 0))
    for s in (veh, comp):
        s.settimeout(0.5)
    return veh, comp


def _drain(sock, until_s: float) -> list[bytes]:
    got = []
    while time.monotonic() < until_s:
        try:
            got.append(sock.recvfrom(65535)[0])
        except socket.timeout:
            break
    return got


@pytest.mark.network
def test_real_datagrams_both_ways_with_loss_and_a_blackout():
    veh, comp = _pair()
    try:
        with UdpProxy(("127.0.0.1", 0), comp.getsockname(), ImpairmentSettings(loss=0.2), seed=3) as px:
            # 200 datagrams: the companion socket's receive buffer holds them all while nobody reads
            for i in range(200):
                veh.sendto(b"up%d" % i, px.listen_addr)
                time.sleep(0.001)
            up = _drain(comp, time.monotonic() + 3.0)
            rx = px.stats.received[UP]
            assert rx == 200 and 0.7 * rx < len(up) < 0.9 * rx
            assert len(up) == px.stats.delivered[UP] == rx - px.stats.dropped[UP]
            # the companion answers the proxy's address, as it answers any vehicle: it reaches the vehicle
            veh.sendto(b"hello", px.listen_addr)
            data, src = None, None
            deadline = time.monotonic() + 2.0
            while data != b"hello" and time.monotonic() < deadline:
                try:
                    data, src = comp.recvfrom(65535)
                except socket.timeout:
                    veh.sendto(b"hello", px.listen_addr)
            assert data == b"hello"
            px.set_settings(loss=0.0)
            comp.sendto(b"down", src)
            assert veh.recvfrom(65535)[0] == b"down"
            deadline = time.monotonic() + 1.0            # the counter follows the send in the proxy's thread
            while px.stats.delivered[DOWN] < 1 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert px.stats.delivered[DOWN] >= 1
            px.blackout(0.5)
            for i in range(20):
                veh.sendto(b"x", px.listen_addr)
            assert _drain(comp, time.monotonic() + 0.3) == []
            assert px.stats.blackout_dropped[UP] == 20
            time.sleep(0.3)
            veh.sendto(b"after", px.listen_addr)
            assert comp.recvfrom(65535)[0] == b"after"
    finally:
        veh.close()
        comp.close()


def test_control_commands():
    veh, comp = _pair()
    try:
        px = UdpProxy(("127.0.0.1", 0), comp.getsockname())
        try:
            assert handle_command(px, "loss 0.3") == "ok"
            assert handle_command(px, "delay 100 50") == "ok"
            assert handle_command(px, "blackout 2") == "ok"
            assert json.loads(handle_command(px, "stats"))["blackouts"] == 1
            assert handle_command(px, "clear") == "ok"
            assert handle_command(px, "loss 2").startswith("error")
            assert handle_command(px, "explode").startswith("error")
        finally:
            px.close()
    finally:
        veh.close()
        comp.close()


@pytest.mark.network
def test_cli_proxy_process_takes_commands_and_stops_on_sigterm():
    veh, comp = _pair()
    p = subprocess.Popen([sys.executable, "-m", "companion.ground.netem", "--listen", "127.0.0.1:0",
                          "--target", "%s:%d" % comp.getsockname(), "--control-port", "0"],
                         stdout=subprocess.PIPE, text=True)
    try:
        info = json.loads(p.stdout.readline())
        ctl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        ctl.settimeout(2.0)
        ctl.sendto(b"blackout 0.4", tuple(info["control"]))
        assert ctl.recvfrom(100)[0] == b"ok"
        veh.sendto(b"lost", tuple(info["listen"]))
        assert _drain(comp, time.monotonic() + 0.2) == []
        time.sleep(0.3)
        veh.sendto(b"kept", tuple(info["listen"]))
        assert comp.recvfrom(100)[0] == b"kept"
        ctl.close()
    finally:
        p.terminate()
        assert p.wait(timeout=5) == 0
        veh.close()
        comp.close()
