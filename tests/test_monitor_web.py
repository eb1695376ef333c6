"""The monitor's web view: the JSON document, the stdlib server's routes, and the page in a real headless
Chromium driven over the W3C WebDriver protocol (stdlib HTTP only) against three moving demo peers."""
from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
import time
import urllib.error
import urllib.request

import pytest

from companion import scenario as scenario_mod
from companion.onboard.bus import BusStats, Kind, Received
from companion.onboard.messages import FlightMode, Phase, StateMsg
from companion.ground.lifetime import die_with_parent
from companion.ground.monitor import BusView, Trails, build_snapshot
from companion.ground.monitor_web import WebView, payload
from companion.scenario import Role
from tests.conftest import free_tcp_port

FLEET = "tweb"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


def _get(url: str, timeout: float = 5.0) -> tuple[int, str, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.headers.get("Content-Type", ""), r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers.get("Content-Type", ""), e.read()


def _snap(now=10.0):
    latest = {("a", Kind.STATE): Received(StateMsg("a", 1e3, (1.0, 2.0, -3.0), (0.0, 0.0, 0.0), 0.0, Role.LEADER,
                                                   FlightMode.OFFBOARD, True, Phase.FORMATION), now - 0.1)}
    return build_snapshot(BusView(frozenset({"a"}), latest), now, fleet=FLEET)


def test_payload_has_vehicles_trails_and_the_scenarios_obstacles_in_the_config_frame():
    sc = scenario_mod.load("leader_avoidance", check_settings=False)
    snap = _snap()
    tr = Trails()
    tr.update(snap)
    doc = json.loads(json.dumps(payload(snap, {"a": tr.get("a")}, sc, BusStats(accepted=3)), allow_nan=False))
    assert doc["fleet"] == FLEET and doc["scenario"] == sc.name and doc["bus"]["accepted"] == 3
    assert doc["vehicles"][0]["pos_cfg_m"] == [1.0, 2.0, 3.0] and doc["vehicles"][0]["trail"] == [[1.0, 2.0, 3.0]]
    assert len(doc["obstacles"]) == len(sc.obstacles)
    b, o = sc.obstacles[0], doc["obstacles"][0]
    assert o["name"] == b.name and o["min"][2] == pytest.approx(-b.hi_ned_m[2])  # altitude up
    assert all(lo <= hi for lo, hi in zip(o["min"], o["max"]))


def test_the_server_serves_the_page_the_script_and_fresh_json_only():
    calls = []

    def get_payload():
        calls.append(1)
        return payload(_snap(10.0 + len(calls)), {})

    with WebView(get_payload, port=0) as web:
        base = f"http://127.0.0.1:{web.port}"
        code, ctype, body = _get(base + "/")
        assert code == 200 and ctype.startswith("text/html") and b"monitor.js" in body
        code, ctype, body = _get(base + "/monitor.js")
        assert code == 200 and "javascript" in ctype and b"api/snapshot" in body
        t = [json.loads(_get(base + "/api/snapshot")[2])["t_s"] for _ in range(2)]
        assert t[1] > t[0]  # computed per request
        assert _get(base + "/../pyproject.toml")[0] == 404
        assert _get(base + "/static/monitor.html")[0] == 404


# ----------------------------------------------------------------------------------------------------
# headless browser


class WebDriver:
    """The few W3C WebDriver commands the test needs, over stdlib HTTP."""

    def __init__(self, port: int):
        self.base = f"http://127.0.0.1:{port}"
        self.sid = None

    def _call(self, method: str, path: str, body=None, timeout: float = 30.0):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base + path, data=data, method=method,
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return json.loads(r.read())["value"]
        except urllib.error.HTTPError as e:
            raise AssertionError(f"WebDriver {method} {path}: {e.code} {e.read()[:500]!r}") from None

    def ready(self) -> bool:
        try:
            return bool(self._call("GET", "/status", timeout=1.0).get("ready"))
        except (OSError, AssertionError):
            return False

    def new_session(self, binary: str, user_data_dir: str):
        args = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-dev-shm-usage", f"--user-data-dir={user_data_dir}", "--window-size=1200,1000"]
        caps = {"capabilities": {"alwaysMatch": {"browserName": "chrome",
                                                 "goog:chromeOptions": {"binary": binary, "args": args}}}}
        self.sid = self._call("POST", "/session", caps, timeout=60.0)["sessionId"]

    def get(self, url: str):
        self._call("POST", f"/session/{self.sid}/url", {"url": url})

    def script(self, js: str):
        return self._call("POST", f"/session/{self.sid}/execute/sync", {"script": js, "args": []})

    def quit(self):
        if self.sid is not None:
            try:
                self._call("DELETE", f"/session/{self.sid}", timeout=15.0)
            finally:
                self.sid = None


_READ_DRAWN = """
const out = {};
for (const c of document.querySelectorAll('svg circle.veh')) {
  const v = c.getAttribute('data-vehicle');
  out[v] = out[v] || {};
  out[v][c.getAttribute('data-view')] = [parseFloat(c.getAttribute('cx')), parseFloat(c.getAttribute('cy'))];
}
const rows = [...document.querySelectorAll('#status tbody tr')].map(r => [r.dataset.vehicle, r.className]);
return {drawn: out, rows: rows, obstacles: document.querySelectorAll('#top rect.obstacle').length,
        plans: document.querySelectorAll('#top polyline.plan').length,
        trails: document.querySelectorAll('#top polyline.trail').length,
        polls: parseInt(document.body.dataset.polls || '0')};
"""


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None or CHROMEDRIVER is None,
                    reason="needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)")
def test_the_page_in_a_headless_browser_draws_every_vehicle_and_follows_it(procs, tmp_path):
    zport, wport, dport = free_tcp_port(), free_tcp_port(), free_tcp_port()
    ep = f"tcp/127.0.0.1:{zport}"
    names = ["p1", "p2", "p3"]
    for i, n in enumerate(names):
        where = ["--listen", ep] if i == 0 else ["--listen", "tcp/127.0.0.1:0", "--connect", ep]
        procs.start(["-m", "companion.onboard.bus", "peer", "--fleet", FLEET, "--name", n, *where, "--lease-ms", "500",
                     "--rate-hz", "20", "--plan-hz", "2"], n)
    mon = procs.start(["-m", "companion.ground.monitor", "--fleet", FLEET, "--connect", ep, "--listen", "tcp/127.0.0.1:0",
                       "--web", str(wport), "--no-tui", "--scenario", "leader_avoidance"], "monitor")
    drv_log = open(tmp_path / "chromedriver.log", "wb")
    drv = subprocess.Popen([CHROMEDRIVER, f"--port={dport}"], stdout=drv_log, stderr=subprocess.STDOUT,
                           start_new_session=True, preexec_fn=die_with_parent())
    procs.procs.append(drv)  # stopped (its process group: chromium too) by the fixture
    wd = WebDriver(dport)
    deadline = time.monotonic() + 20.0
    while not wd.ready():
        assert time.monotonic() < deadline and drv.poll() is None, "chromedriver did not start"
        time.sleep(0.1)
    deadline = time.monotonic() + 20.0
    while _get_or_none(f"http://127.0.0.1:{wport}/api/snapshot") is None:
        assert time.monotonic() < deadline and mon.poll() is None, mon.log_path.read_text()
        time.sleep(0.1)
    with tempfile.TemporaryDirectory(dir=tmp_path) as profile:
        wd.new_session(CHROMIUM, profile)
        try:
            wd.get(f"http://127.0.0.1:{wport}/")
            deadline = time.monotonic() + 20.0
            while True:
                first = wd.script(_READ_DRAWN)
                if set(first["drawn"]) == set(names) and all(len(v) == 2 for v in first["drawn"].values()):
                    break
                assert time.monotonic() < deadline, f"vehicles not drawn: {first}"
                time.sleep(0.2)
            t_first = time.monotonic()
            time.sleep(1.0)
            second = wd.script(_READ_DRAWN)
            t_second = time.monotonic()
        finally:
            wd.quit()
    assert set(second["drawn"]) == set(names)
    for n in names:  # demo peers fly along x at 1 m/s: the drawn x moves in both views
        assert second["drawn"][n]["top"][0] != first["drawn"][n]["top"][0], (first, second)
        assert second["drawn"][n]["side"][0] != first["drawn"][n]["side"][0], (first, second)
    assert sorted(r[0] for r in second["rows"]) == names and all(r[1] == "ok" for r in second["rows"])
    assert second["obstacles"] > 0 and second["plans"] == 3 and second["trails"] == 3
    rate = (second["polls"] - first["polls"]) / (t_second - t_first)
    print(f"\npage polled at {rate:.1f} Hz")   # measured, not asserted (a loaded machine polls slower)
    assert second["polls"] > first["polls"]       # it keeps polling


def _get_or_none(url: str):
    try:
        return _get(url, timeout=1.0)
    except OSError:
        return None
