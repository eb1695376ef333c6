"""An impairing UDP proxy for fault injection: loss, delay and jitter, duplicates, reordering, blackouts.

It sits between a vehicle (the simulator) and its companion on loopback, like ``tc netem`` on a link,
but needs no privileges and impairs each direction on its own::

    sim  --(sends to LISTEN)-->  proxy  --(forwards to TARGET)-->  companion (udpin on TARGET)
    sim  <--(answers to the sim's address)--  proxy  <--(replies to the proxy's socket)--  companion

The decisions are pure (``Impairment.plan``: time and random numbers in, delivery times out) so they are
tested without sockets; ``UdpProxy`` does the I/O in one thread with a heap of pending deliveries.

Run alone::

    python -m companion.ground.netem --listen 127.0.0.1:15540 --target 127.0.0.1:14540 \\
        --loss 0.2 --delay-ms 100 --jitter-ms 50 --control-port 0

The control port (UDP, 127.0.0.1) takes text commands: ``blackout SECONDS``, ``loss P``, ``delay MS
JITTER_MS``, ``duplicate P``, ``reorder P``, ``clear``, ``stats`` (answered with the counters as JSON).
"""
from __future__ import annotations

import argparse
import dataclasses
import heapq
import json
import logging
import random
import select
import signal
import socket
import threading
import time
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

#: Directions, as seen from the vehicle.
UP = "to_companion"      # vehicle -> companion (telemetry)
DOWN = "to_vehicle"      # companion -> vehicle (setpoints, commands)


@dataclass(frozen=True)
class ImpairmentSettings:
    """What one direction of the link suffers.

    Attributes
    ----------
    loss : float
        Probability that a datagram is dropped, 0..1.
    delay_s, jitter_s : float
        Each datagram is delivered ``delay_s`` later, plus a uniform ``[-jitter_s, +jitter_s]`` (never
        before it arrived). Jitter larger than the spacing of datagrams reorders them.
    duplicate : float
        Probability that a datagram is delivered twice (the copy 1 ms later).
    reorder : float
        Probability that a datagram is held back by an extra ``reorder_hold_s`` (so later ones overtake).
    reorder_hold_s : float
        How long a reordered datagram is held back.
    """

    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_hold_s: float = 0.03

    def __post_init__(self):
        for name in ("loss", "duplicate", "reorder"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be within 0..1, got {v}")
        for name in ("delay_s", "jitter_s", "reorder_hold_s"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class Impairment:
    """Pure decisions for one direction: which datagrams arrive, and when.

    ``blackout_until_s`` drops everything that arrives before that time (a radio blackout).
    """

    settings: ImpairmentSettings = field(default_factory=ImpairmentSettings)
    blackout_until_s: float = -1.0

    def plan(self, t_s: float, rng: random.Random) -> list[float]:
        """Delivery times for a datagram that arrived at ``t_s`` (empty: dropped)."""
        s = self.settings
        if t_s < self.blackout_until_s:
            return []
        if s.loss > 0.0 and rng.random() < s.loss:
            return []
        t = t_s + s.delay_s
        if s.jitter_s > 0.0:
            t += rng.uniform(-s.jitter_s, s.jitter_s)
        if s.reorder > 0.0 and rng.random() < s.reorder:
            t += s.reorder_hold_s
        t = max(t, t_s)
        out = [t]
        if s.duplicate > 0.0 and rng.random() < s.duplicate:
            out.append(t + 0.001)
        return out


@dataclass
class ProxyStats:
    """Counters per direction (datagrams received, delivered, dropped, duplicated, blacked out)."""

    received: dict = field(default_factory=lambda: {UP: 0, DOWN: 0})
    delivered: dict = field(default_factory=lambda: {UP: 0, DOWN: 0})
    dropped: dict = field(default_factory=lambda: {UP: 0, DOWN: 0})
    blackout_dropped: dict = field(default_factory=lambda: {UP: 0, DOWN: 0})
    duplicated: dict = field(default_factory=lambda: {UP: 0, DOWN: 0})
    blackouts: int = 0

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


class UdpProxy:
    """The proxy's I/O: two sockets, one thread, a heap of timed deliveries.

    Parameters
    ----------
    listen : (host, port)
        Where the vehicle sends (port 0: any free port; see ``listen_addr``).
    target : (host, port)
        Where the companion listens.
    back_bind : str, optional
        Local address of the companion-facing socket (default: the listen address); set it when the
        companion is on another host than the vehicle (a relay between network namespaces).
    up, down : ImpairmentSettings
        Impairment towards the companion and towards the vehicle.
    seed : int
        Seed of the random decisions (repeatable runs).
    clock : callable
        Monotonic seconds (injectable).
    """

    def __init__(self, listen: tuple[str, int], target: tuple[str, int], up: ImpairmentSettings | None = None,
                 down: ImpairmentSettings | None = None, seed: int = 0, clock=time.monotonic,
                 back_bind: str | None = None):
        self._clock = clock
        self._rng = random.Random(seed)
        self._imp = {UP: Impairment(up or ImpairmentSettings()), DOWN: Impairment(down or ImpairmentSettings())}
        self._target = target
        self._vehicle_addr: tuple[str, int] | None = None
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # faces the vehicle
        self._front.bind(listen)
        self._back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)    # faces the companion
        self._back.bind((back_bind or listen[0], 0))   # another address when the target is on another host
        self._heap: list[tuple[float, int, str, bytes]] = []
        self._seq = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.stats = ProxyStats()

    @property
    def listen_addr(self) -> tuple[str, int]:
        return self._front.getsockname()

    def start(self) -> "UdpProxy":
        self._thread = threading.Thread(target=self._run, name="netem", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._front.close()
        self._back.close()

    def __enter__(self) -> "UdpProxy":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- control ---------------------------------------------------------------------------------------
    def set_settings(self, direction: str | None = None, **changes) -> None:
        """Change the impairment of one direction (or both when ``direction`` is None)."""
        with self._lock:
            for d in ((direction,) if direction else (UP, DOWN)):
                self._imp[d].settings = dataclasses.replace(self._imp[d].settings, **changes)

    def blackout(self, duration_s: float) -> None:
        """Drop everything, both ways, for ``duration_s`` from now."""
        with self._lock:
            until = self._clock() + duration_s
            for imp in self._imp.values():
                imp.blackout_until_s = until
            self.stats.blackouts += 1

    def inject(self, data: bytes, direction: str = UP) -> None:
        """Deliver ``data`` as if the vehicle (``UP``: from the proxy's companion-facing socket, the address
        the companion pinned) or the companion (``DOWN``) had sent it, impaired like the rest (fuzz tests)."""
        if direction not in (UP, DOWN):
            raise ValueError(f"direction must be {UP!r} or {DOWN!r}")
        self._enqueue(direction, bytes(data), self._clock())

    def clear(self) -> None:
        with self._lock:
            for imp in self._imp.values():
                imp.settings = ImpairmentSettings()
                imp.blackout_until_s = -1.0

    # -- the loop --------------------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            now = self._clock()
            with self._lock:
                wait = min(0.05, max(0.0, self._heap[0][0] - now)) if self._heap else 0.05
            ready, _, _ = select.select([self._front, self._back], [], [], wait)
            now = self._clock()
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if sock is self._front:
                    self._vehicle_addr = addr
                    self._enqueue(UP, data, now)
                else:
                    self._enqueue(DOWN, data, now)
            self._deliver(self._clock())

    def _enqueue(self, direction: str, data: bytes, now: float) -> None:
        with self._lock:
            self.stats.received[direction] += 1
            imp = self._imp[direction]
            blacked = now < imp.blackout_until_s
            times = imp.plan(now, self._rng)
            if not times:
                key = "blackout_dropped" if blacked else "dropped"
                getattr(self.stats, key)[direction] += 1
                return
            if len(times) > 1:
                self.stats.duplicated[direction] += 1
            for t in times:
                self._seq += 1
                heapq.heappush(self._heap, (t, self._seq, direction, data))

    def _deliver(self, now: float) -> None:
        while True:
            with self._lock:
                if not self._heap or self._heap[0][0] > now:
                    return
                _, _, direction, data = heapq.heappop(self._heap)
            try:
                if direction == UP:
                    self._back.sendto(data, self._target)
                elif self._vehicle_addr is not None:
                    self._front.sendto(data, self._vehicle_addr)
                else:
                    continue
            except OSError:
                continue
            with self._lock:
                self.stats.delivered[direction] += 1


def handle_command(proxy: UdpProxy, text: str) -> str:
    """Apply one control command (see the module docstring); returns the reply."""
    words = text.strip().split()
    if not words:
        return "error: empty command"
    cmd, args = words[0].lower(), words[1:]
    try:
        if cmd == "blackout" and len(args) == 1:
            proxy.blackout(float(args[0]))
        elif cmd == "loss" and len(args) == 1:
            proxy.set_settings(loss=float(args[0]))
        elif cmd == "delay" and len(args) in (1, 2):
            proxy.set_settings(delay_s=float(args[0]) / 1e3, jitter_s=float(args[1]) / 1e3 if len(args) > 1 else 0.0)
        elif cmd == "duplicate" and len(args) == 1:
            proxy.set_settings(duplicate=float(args[0]))
        elif cmd == "reorder" and len(args) == 1:
            proxy.set_settings(reorder=float(args[0]))
        elif cmd == "clear" and not args:
            proxy.clear()
        elif cmd == "stats" and not args:
            return json.dumps(proxy.stats.as_dict())
        else:
            return f"error: unknown command {text.strip()!r}"
    except ValueError as e:
        return f"error: {e}"
    return "ok"


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected HOST:PORT") from None
    if not host or not 0 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: expected HOST:PORT with a port 0..65535")
    return host, p


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.ground.netem", description=__doc__.splitlines()[0])
    ap.add_argument("--listen", type=_addr, required=True, help="HOST:PORT the vehicle sends to")
    ap.add_argument("--target", type=_addr, required=True, help="HOST:PORT the companion listens on")
    ap.add_argument("--loss", type=float, default=0.0, help="drop probability each way")
    ap.add_argument("--delay-ms", type=float, default=0.0)
    ap.add_argument("--jitter-ms", type=float, default=0.0)
    ap.add_argument("--duplicate", type=float, default=0.0)
    ap.add_argument("--reorder", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--back-bind", default=None, help="local address towards the target (default: --listen's)")
    ap.add_argument("--control-port", type=int, default=None, help="UDP port on 127.0.0.1 for commands (0: any)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s netem %(levelname)s %(message)s")
    try:
        s = ImpairmentSettings(args.loss, args.delay_ms / 1e3, args.jitter_ms / 1e3, args.duplicate, args.reorder)
    except ValueError as e:
        ap.error(str(e))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with UdpProxy(args.listen, args.target, s, s, seed=args.seed, back_bind=args.back_bind) as proxy:
        ctl = None
        if args.control_port is not None:
            ctl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            ctl.bind(("127.0.0.1", args.control_port))
        print(json.dumps({"listen": proxy.listen_addr, "control": ctl.getsockname() if ctl else None}), flush=True)
        while not stop.is_set():
            if ctl is None:
                stop.wait(0.2)
                continue
            ready, _, _ = select.select([ctl], [], [], 0.2)
            if ready:
                data, addr = ctl.recvfrom(4096)
                ctl.sendto(handle_command(proxy, data.decode("utf-8", "replace")).encode(), addr)
        log.info("stats %s", json.dumps(proxy.stats.as_dict()))
        if ctl is not None:
            ctl.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
