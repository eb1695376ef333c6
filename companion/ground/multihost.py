"""Several hosts on one machine: each vehicle and the simulator in its own Linux network namespace.

``NetnsLab`` builds a small switched network (a bridge in a namespace of its own, one veth link per host,
addresses from 198.18.0.0/24, the block set aside for network tests) and removes all of it on exit.
``HostPlacement`` tells the SITL driver (``companion.ground.sitl.run``, ``SitlSettings.placement``) to
start the simulator in the ``sim`` host and each companion in its vehicle's host, so that vehicles talk to
each other (Zenoh) and to their autopilots (MAVLink) only over those links, laid out as on a real fleet:

- the *radio network* between vehicles: every host's ``eth0`` on one switch (198.18.0.0/24), Zenoh only;
- each vehicle's *autopilot link*: a point-to-point link ``ap`` from its host to the simulator's host
  (198.19.k.0/30), MAVLink only. Inside the simulator's host one relay per vehicle
  (``companion.ground.netem``) carries that vehicle's MAVLink between the simulator's loopback and the link.

Cutting a vehicle's radio (``NetnsLab.set_link(vehicle, up=False)``: ``ip link set eth0 down`` in its
host) partitions it from the fleet's Zenoh while it keeps its autopilot; cutting ``ap`` cuts its
companion off its autopilot.

Needs root and ``ip`` (iproute2); ``NetnsLab.available()`` says why not when it cannot run.
"""
from __future__ import annotations

import ctypes
import os
import re
import shutil
import socket
import subprocess
import threading
from dataclasses import dataclass, field
from pathlib import Path

SUBNET = "198.18.0"          # RFC 2544 benchmarking block: never routed, never someone else's host
MAVLINK_PORT = 14540         # every vehicle host listens here (hosts are separate: no clash)
ZENOH_PORT = 7447


class NetnsUnavailable(RuntimeError):
    """Network namespaces cannot be created here (not root, no iproute2, or the kernel refuses)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=10)


class NetnsLab:
    """A switch and ``hosts`` network namespaces, each with one link to the switch.

    Parameters
    ----------
    hosts : list of str
        Host names (letters, digits, ``_``, ``-``); each becomes a namespace with interface ``eth0``.
    tag : str, optional
        Prefix of the namespace names (default: ``fc<pid>``), so parallel runs do not collide.
    """

    def __init__(self, hosts: list[str], tag: str | None = None):
        if len(set(hosts)) != len(hosts) or not hosts:
            raise ValueError("hosts must be distinct and non-empty")
        if len(hosts) > 200:
            raise ValueError("at most 200 hosts")
        self.hosts = list(hosts)
        self.tag = tag or f"fc{os.getpid()}"
        self.switch = f"{self.tag}-sw"
        self._ns = {h: f"{self.tag}-{re.sub(r'[^A-Za-z0-9_-]', '_', h)}"[:60] for h in hosts}
        self._made: list[str] = []

    @staticmethod
    def available() -> str | None:
        """None when namespaces can be made here; otherwise the reason."""
        if shutil.which("ip") is None:
            return "iproute2 ('ip') is not installed"
        if os.geteuid() != 0:
            return "creating network namespaces needs root"
        probe = f"fcprobe{os.getpid()}"
        r = _ip("netns", "add", probe, check=False)
        if r.returncode != 0:
            return f"'ip netns add' failed: {r.stderr.strip()}"
        _ip("netns", "del", probe, check=False)
        return None

    def addr(self, host: str) -> str:
        """The host's address on the lab network."""
        return f"{SUBNET}.{self.hosts.index(host) + 1}"

    def ns(self, host: str) -> str:
        return self._ns[host]

    def prefix(self, host: str) -> list[str]:
        """Command prefix that runs a program inside ``host``."""
        return ["ip", "netns", "exec", self._ns[host]]

    def udp_socket(self, host: str) -> socket.socket:
        """A UDP socket bound to 127.0.0.1 (any port) inside ``host``, usable from this process.

        A helper thread enters the namespace (``setns`` changes only the calling thread) and opens it.
        """
        out: dict = {}

        def work():
            try:
                libc = ctypes.CDLL(None, use_errno=True)
                fd = os.open(f"/var/run/netns/{self._ns[host]}", os.O_RDONLY)
                try:
                    if libc.setns(fd, 0x40000000) != 0:        # CLONE_NEWNET
                        raise OSError(ctypes.get_errno(), "setns failed")
                finally:
                    os.close(fd)
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("127.0.0.1", 0))
                out["sock"] = s
            except OSError as e:
                out["error"] = e

        th = threading.Thread(target=work)
        th.start()
        th.join()
        if "error" in out:
            raise NetnsUnavailable(f"cannot open a socket in {host}: {out['error']}")
        return out["sock"]

    def set_link(self, host: str, up: bool, iface: str = "eth0") -> None:
        """Plug (``up``) or unplug one of the host's links (``eth0``: its link to the switch)."""
        _ip("-n", self._ns[host], "link", "set", iface, "up" if up else "down")

    def add_p2p(self, a: str, b: str, k: int) -> tuple[str, str]:
        """A point-to-point link between hosts ``a`` and ``b`` (``198.19.k.1`` on ``a``, ``.2`` on ``b``).

        The interface is ``p2p<k>`` on ``a`` and ``ap`` on ``b`` (one such link per ``b``). Returns the
        two addresses.
        """
        if not 0 <= k <= 255:
            raise ValueError("k must be 0..255")
        na, nb = self._ns[a], self._ns[b]
        aa, ab = f"198.19.{k}.1", f"198.19.{k}.2"
        _ip("-n", na, "link", "add", f"p2p{k}", "type", "veth", "peer", "name", "ap")
        _ip("-n", na, "link", "set", "ap", "netns", nb)
        _ip("-n", na, "addr", "add", f"{aa}/30", "dev", f"p2p{k}")
        _ip("-n", nb, "addr", "add", f"{ab}/30", "dev", "ap")
        _ip("-n", na, "link", "set", f"p2p{k}", "up")
        _ip("-n", nb, "link", "set", "ap", "up")
        return aa, ab

    def __enter__(self) -> "NetnsLab":
        why = self.available()
        if why is not None:
            raise NetnsUnavailable(why)
        try:
            self._add_ns(self.switch)
            _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.switch, "link", "set", "br0", "up")
            for k, h in enumerate(self.hosts):
                ns = self._ns[h]
                self._add_ns(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
                # create the pair inside the host's namespace, then move the switch end to the switch
                _ip("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", f"p{k}")
                _ip("-n", ns, "link", "set", f"p{k}", "netns", self.switch)
                _ip("-n", self.switch, "link", "set", f"p{k}", "master", "br0")
                _ip("-n", self.switch, "link", "set", f"p{k}", "up")
                _ip("-n", ns, "addr", "add", f"{self.addr(h)}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
        except (subprocess.CalledProcessError, OSError) as e:
            self.close()
            detail = e.stderr.strip() if isinstance(e, subprocess.CalledProcessError) else str(e)
            raise NetnsUnavailable(f"could not build the lab network: {detail}") from e
        return self

    def _add_ns(self, name: str) -> None:
        _ip("netns", "add", name)
        self._made.append(name)

    def close(self) -> None:
        """Delete every namespace made (their links go with them)."""
        for name in reversed(self._made):
            _ip("netns", "del", name, check=False)
        self._made.clear()

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class HostPlacement:
    """Where the SITL driver runs what: the simulator in host ``sim``, vehicle ``v`` in host ``v``.

    Used through ``SitlSettings.placement``: ``rewrite_config`` points each companion's MAVLink and Zenoh
    at its host's address; ``prefix`` wraps each process; ``relays`` are the simulator-side MAVLink
    relays (``python -m companion.ground.netem`` arguments) the driver starts in the ``sim`` host.
    """

    lab: NetnsLab
    sim_host: str = "sim"
    leader: str = ""
    vehicles: list[str] = field(default_factory=list)
    _ap: dict = field(default_factory=dict)     # vehicle -> (sim side, vehicle side) autopilot-link addresses

    def __post_init__(self):
        for k, v in enumerate(self.vehicles):
            self._ap[v] = self.lab.add_p2p(self.sim_host, v, k)

    def prefix(self, name: str) -> list[str]:
        host = self.sim_host if name == "sim" or name.startswith("relay-") else name.split("#")[0]
        return self.lab.prefix(host)

    def rewrite_config(self, path: Path, vehicle: str) -> None:
        """Point the generated vehicle file at the lab network (MAVLink from the relay, Zenoh peers)."""
        a = self.lab.addr(vehicle)
        text = path.read_text()
        text = re.sub(r'(?m)^url = ".*"$', f'url = "udpin:{self._ap[vehicle][1]}:{MAVLINK_PORT}"', text)
        m = re.search(r'(?m)^listen = \["(\w+)/', text)
        proto = m.group(1) if m else "tcp"          # tls/ when the fleet has certificates
        text = re.sub(r'(?m)^listen = \[.*\]$', f'listen = ["{proto}/{a}:{ZENOH_PORT}"]', text)
        connect = "[]" if vehicle == self.leader else f'["{proto}/{self.lab.addr(self.leader)}:{ZENOH_PORT}"]'
        text = re.sub(r'(?m)^connect = \[.*\]$', f"connect = {connect}", text)
        path.write_text(text)

    def relays(self, port_base: int) -> list[tuple[str, list[str]]]:
        """``(name, args)`` of one relay per vehicle: simulator loopback port -> vehicle host."""
        out = []
        for i, v in enumerate(self.vehicles):
            out.append((f"relay-{v}", ["-m", "companion.ground.netem", "--listen", f"127.0.0.1:{port_base + i}",
                                       "--target", f"{self._ap[v][1]}:{MAVLINK_PORT}",
                                       "--back-bind", self._ap[v][0]]))
        return out

    def monitor_endpoint(self, proto: str = "tls") -> str:
        return f"{proto}/{self.lab.addr(self.leader)}:{ZENOH_PORT}"
