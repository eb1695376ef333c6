"""Child processes that never outlive the tool that started them.

The SITL driver (``companion/ground/sitl.py``), ``./scripts/fly`` and the test fixtures start the
simulator and the companions as child processes in their own sessions (so that a Ctrl-C in the terminal
reaches only the driver, which then stops them in order). Two things make sure none is left running:

- **The driver dies** (SIGKILL, a crash, an OOM kill): every child is started with
  :func:`die_with_parent` as ``preexec_fn``, which asks the Linux kernel to send it SIGKILL when its parent
  goes away (``prctl(PR_SET_PDEATHSIG)``), and kills the child at once if the parent was already gone
  before that request took effect. The kernel watches the *thread* that started the child: start children
  from a thread that lives at least as long as they should (the main thread, or the thread that also
  stops them). On other systems this is not available and the function returns None (documented
  limitation; the SITL loop is only supported on Linux).
- **The driver is asked to stop** (SIGTERM, SIGHUP, Ctrl-C): :func:`stop_on_signals` turns SIGTERM and
  SIGHUP into ``KeyboardInterrupt`` in the driver, so its ``finally`` blocks run and stop the children the
  gentle way (companions SIGTERM, then the simulator SIGINT, each SIGKILL after a timeout).

Use::

    p = subprocess.Popen(args, start_new_session=True, preexec_fn=die_with_parent())
    with stop_on_signals():
        ...  # run, and stop every child in a finally block
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import signal
import sys
import threading
from typing import Callable, Iterator

PR_SET_PDEATHSIG = 1

_libc = None
if sys.platform.startswith("linux"):
    try:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        _prctl = _libc.prctl
        _prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
        _prctl.restype = ctypes.c_int
    except (OSError, AttributeError):  # no usable libc: fall back to no parent-death signal
        _libc = None


def die_with_parent(sig: int = signal.SIGKILL) -> Callable[[], None] | None:
    """A ``preexec_fn`` that makes the child receive ``sig`` when the process starting it dies.

    Returns None where the kernel offers no parent-death signal (non-Linux); ``Popen(preexec_fn=None)``
    then behaves as usual.
    """
    if _libc is None:
        return None
    parent = os.getpid()

    def _preexec() -> None:  # runs in the child between fork and exec: nothing but two system calls
        _prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        if os.getppid() != parent:      # the parent died before prctl: nobody would ever stop us
            os.kill(os.getpid(), sig)

    return _preexec


def _raise_interrupt(signum, _frame):
    raise KeyboardInterrupt(f"signal {signum}")


@contextlib.contextmanager
def stop_on_signals(signals=(signal.SIGTERM, signal.SIGHUP)) -> Iterator[None]:
    """Within the block, ``signals`` raise ``KeyboardInterrupt`` (as Ctrl-C does) so cleanup code runs.

    Only in the main thread (signal handlers can only be set there); elsewhere the block runs unchanged.
    The previous handlers are restored on exit.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {}
    for s in signals:
        old[s] = signal.signal(s, _raise_interrupt)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
