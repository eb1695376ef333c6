"""Nothing left behind: a ``fly`` run that is stopped (SIGTERM, Ctrl-C) or killed (SIGKILL) leaves no
simulator or companion process running (real processes; Linux /proc)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.ground.lifetime import die_with_parent
from tests.conftest import ROOT

DATA = Path(__file__).parent / "data"

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="needs Linux (/proc, PDEATHSIG)")


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, parent pid) of a process, or None when it does not exist."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    fields = text[text.rindex(")") + 2:].split()   # after "pid (comm) "
    return fields[0], int(fields[1])


def alive(pid: int) -> bool:
    """Running or sleeping (a zombie waiting for its new parent to reap it counts as gone)."""
    st = _stat(pid)
    return st is not None and st[0] not in ("Z", "X")


def descendants(pid: int) -> set[int]:
    parent_of = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            st = _stat(int(d.name))
            if st is not None:
                parent_of[int(d.name)] = st[1]
    out, frontier = set(), {pid}
    while frontier:
        kids = {c for c, p in parent_of.items() if p in frontier and c not in out}
        out |= kids
        frontier = kids
    return out


def _events(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            pass    # a line being written
    return out


def _start_fly(tmp_path: Path, scenario: str) -> tuple[subprocess.Popen, Path]:
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", FLY_CWD=str(tmp_path))
    log = open(tmp_path / "fly.out", "wb")
    p = subprocess.Popen([sys.executable, "-m", "companion.ground.fly", str(DATA / f"{scenario}.toml"), "--quiet",
                          "--out", str(out)], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                         start_new_session=True, preexec_fn=die_with_parent())
    log.close()
    return p, out


def _wait_fleet_started(p: subprocess.Popen, out: Path, names: list[str], tmp_path: Path, timeout_s: float = 150.0):
    """Until every companion has seen the whole fleet alive on Zenoh (simulator and companions running)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert p.poll() is None, (tmp_path / "fly.out").read_text()[-3000:]
        if all(any(e.get("ev") == "fleet_alive" for e in _events(out / "logs" / n / f"{n}.jsonl")) for n in names):
            return
        time.sleep(0.3)
    pytest.fail(f"the fleet did not start in {timeout_s} s: {(tmp_path / 'fly.out').read_text()[-3000:]}")


def _gone_within(pids: set[int], timeout_s: float) -> set[int]:
    deadline = time.monotonic() + timeout_s
    left = set(pids)
    while left and time.monotonic() < deadline:
        left = {q for q in left if alive(q)}
        time.sleep(0.05)
    return left


def _cleanup(p: subprocess.Popen, pids: set[int]) -> None:
    for q in pids:
        if alive(q):
            try:
                os.kill(q, signal.SIGKILL)
            except ProcessLookupError:
                pass
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGKILL)
    p.wait(10.0)


@pytest.mark.fleet
@pytest.mark.slow
@pytest.mark.network
def test_a_killed_driver_takes_the_simulator_and_every_companion_with_it(tmp_path):
    p, out = _start_fly(tmp_path, "sitl_trio")
    kids: set[int] = set()
    try:
        _wait_fleet_started(p, out, ["leader", "f1", "f2"], tmp_path)
        kids = descendants(p.pid)
        assert len(kids) >= 4, kids                   # the simulator and three companions
        os.kill(p.pid, signal.SIGKILL)
        p.wait(5.0)
        left = _gone_within(kids, 5.0)
        assert not left, f"still running after the driver was killed: {left}"
    finally:
        _cleanup(p, kids)


@pytest.mark.fleet
@pytest.mark.slow
@pytest.mark.network
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "Ctrl-C"])
def test_a_stopped_run_stops_every_process_before_it_exits(tmp_path, sig):
    p, out = _start_fly(tmp_path, "sitl_solo")
    kids: set[int] = set()
    try:
        _wait_fleet_started(p, out, ["leader"], tmp_path)
        kids = descendants(p.pid)
        assert len(kids) >= 2, kids                   # the simulator and the companion
        os.kill(p.pid, sig)
        rc = p.wait(60.0)                            # companions get 10 s, the simulator 15 s
        assert rc == 130, (tmp_path / "fly.out").read_text()[-3000:]
        left = _gone_within(kids, 1.0)
        assert not left, f"still running after the run stopped: {left}"
        assert "interrupted" in (tmp_path / "fly.out").read_text()
    finally:
        _cleanup(p, kids)


def test_die_with_parent_kills_a_child_whose_parent_is_killed(tmp_path):
    """The mechanism alone: a middle process starts a sleeper with die_with_parent and is SIGKILLed."""
    code = ("import subprocess, sys, time\n"
            "from companion.ground.lifetime import die_with_parent\n"
            "c = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'], preexec_fn=die_with_parent())\n"
            "print(c.pid, flush=True)\n"
            "time.sleep(60)\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    mid = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True,
                           start_new_session=True, preexec_fn=die_with_parent())
    child = None
    try:
        child = int(mid.stdout.readline())
        assert alive(child)
        os.kill(mid.pid, signal.SIGKILL)
        mid.wait(5.0)
        assert not _gone_within({child}, 5.0)
    finally:
        mid.stdout.close()
        if child is not None and alive(child):
            os.kill(child, signal.SIGKILL)
        if mid.poll() is None:
            mid.kill()
            mid.wait(5.0)
