"""Shared fixtures: free loopback ports and process cleanup for network tests."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from companion.ground.lifetime import die_with_parent
from companion.ground.sitl import free_tcp_port, free_udp_block, stop_process  # noqa: F401  (shared helpers)

ROOT = Path(__file__).resolve().parent.parent

# The tests (and the companions they start) use compiled follower NLP functions when the cache already
# has them, and never start the minutes-long background compile of the default "auto" mode
# (companion/onboard/codecache.py); tests/test_codecache.py sets its own modes.
os.environ.setdefault("FORMATION_MPC_COMPILE", "cached")


def _realtime(item) -> bool:
    return item.get_closest_marker("network") is not None or "procs" in getattr(item, "fixturenames", ())


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``./scripts/test`` runs two workers, ``--dist loadgroup``) the tests that start
    real processes run in two groups, each one test after another on its own worker: ``fleet`` (marked
    ``fleet``: companions flying against a simulator in real time, about 0.7 of a core each) and
    ``realtime`` (the other ``network`` tests and those using the ``procs`` fixture: a simulator or a
    Zenoh peer against a fake, mostly waiting). The pure tests fill in around them. So a fleet never
    flies beside another fleet, and every real-time test has at most one other test beside it, as when
    all of them were one group (the suite then took 14:25, all of it waiting on that group; two groups
    with fleets in both failed three of them, one with a ground-truth contact). xdist hands out the largest work units first,
    so the two groups start at once on different workers."""
    for item in items:
        if item.get_closest_marker("fleet") is not None:
            item.add_marker(pytest.mark.xdist_group("fleet"))
        elif _realtime(item):
            item.add_marker(pytest.mark.xdist_group("realtime"))


def free_udp_ports(count: int) -> list[int]:
    """``count`` consecutive free UDP ports on 127.0.0.1 (a block, for ``--port-base``)."""
    base = free_udp_block(count)
    return list(range(base, base + count))


@pytest.fixture
def udp_ports():
    return free_udp_ports


class ProcessGroup:
    """Starts processes in their own session and kills them all at teardown, even on failure; the kernel
    kills them if the test process dies first (``die_with_parent``)."""

    def __init__(self, tmp_path: Path):
        self.procs: list[subprocess.Popen] = []
        self.tmp_path = tmp_path

    def start(self, args: list[str], name: str, **kw) -> subprocess.Popen:
        log = open(self.tmp_path / f"{name}.log", "wb")
        env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
        env.update(kw.pop("env", {}))
        kw.setdefault("preexec_fn", die_with_parent())
        p = subprocess.Popen([sys.executable, *args], stdout=log, stderr=subprocess.STDOUT,
                             cwd=ROOT, env=env, start_new_session=True, **kw)
        p.log_path = self.tmp_path / f"{name}.log"  # type: ignore[attr-defined]
        self.procs.append(p)
        return p

    def stop(self, p: subprocess.Popen, sig=signal.SIGINT, timeout: float = 10.0) -> int:
        return stop_process(p, sig, timeout)

    def stop_all(self):
        for p in reversed(self.procs):
            self.stop(p)


@pytest.fixture
def procs(tmp_path):
    group = ProcessGroup(tmp_path)
    try:
        yield group
    finally:
        group.stop_all()


def field_example_with_keys(tmp_path: Path) -> Path:
    """The field example copied with its scenario path intact and its (never committed) signing keys and
    certificates created, so it loads as on a provisioned fleet."""
    import shutil

    from mavsign import write_key
    root = Path(__file__).resolve().parent.parent
    d = tmp_path / "config" / "fleets" / "field_example"
    shutil.copytree(root / "config" / "fleets" / "field_example", d)
    (tmp_path / "config" / "scenarios").symlink_to(root / "config" / "scenarios")
    (d / "keys").mkdir(mode=0o700)
    for sysid in (1, 2, 3, 4):
        write_key(d / "keys" / f"{sysid}.key")
    from companion.ground.certs import main as certs_main

    if not (d / "certs" / "ca.pem").exists():
        assert certs_main(["--out", str(d / "certs"), "--fleet", "field_demo", "--vehicles", "leader,f1,f2,f3",
                           "--monitor", "--host", "leader=10.42.0.11", "--host", "f1=10.42.0.12"]) == 0
    return d
