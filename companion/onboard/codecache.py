"""Compiled NLP functions, built once per problem structure and cached on disk (an adapter: files, gcc).

The follower MPC's NLP functions (objective, constraints, their derivatives and the Lagrangian Hessian)
can run as CasADi's interpreted SX virtual machine or as C compiled to a shared object. The compiled form
is about 1.7x faster per solve but takes minutes of ``gcc -O1`` for N = 10, so it must never be paid in
flight: the shared object is built once and kept under the cache directory, named by a hash of the
problem's structure (the serialised constraint and objective functions, which carry every setting baked
into them), the CasADi version, the machine and the compiler flags. Every later process with the same
structure loads it in milliseconds.

Directory: ``$FORMATION_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/formation-companion`` (default
``~/.cache/formation-companion``); files ``mpc/<name>_<key>.so``.

Use: ``FollowerMPC(settings, slot, boxes, compiled=codecache.loader(settings.compiled))``. The planning
core (``companion.core.follower``) never compiles, reads the environment or touches files: it hands the
problem's structure to the loader it is given and loads the object the loader returns.

Modes (``CompileMode``; the ``[mpc.follower] compiled`` setting, overridden by the environment variable
``FORMATION_MPC_COMPILE`` when set, read when a problem is built):

- ``auto`` (default): load the cached object; if there is none, start one detached background compile
  (``nice 19``, one per key across processes, a lock file marks it) and run interpreted in this process;
- ``cached``: load the cached object if there is one, never compile (the tests use this);
- ``wait``: compile now if needed and wait for it (the install step: ``python -m companion.ground.build_mpc``
  builds the default structures and every scenario's, ``./scripts/build-mpc``);
- ``off``: always interpreted.

Without a C compiler (``$CC``, default ``gcc``, not on the PATH) or when a compile fails, the problem runs
interpreted and the reason is logged once. It never reads the clock for planning.
"""
from __future__ import annotations

import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from companion.core.follower import CompileMode

log = logging.getLogger(__name__)

CACHE_ENV = "FORMATION_CACHE_DIR"
MODE_ENV = "FORMATION_MPC_COMPILE"
FLAGS = ("-O1", "-fPIC", "-shared")
_LOCK_STALE_S = 3600.0   # a lock older than this is from a compile that died: ignored
# the functions an nlpsol loaded from a shared object looks up (the oracle and its derivatives)
_FUNCTIONS = ("nlp_f", "nlp_g", "nlp_grad", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l")


def effective_mode(setting: str) -> CompileMode:
    """The mode in force: ``FORMATION_MPC_COMPILE`` if set (and valid), else ``setting``."""
    env = os.environ.get(MODE_ENV, "").strip().lower()
    if env:
        try:
            return CompileMode(env)
        except ValueError:
            log.warning("%s=%r is not one of %s: using %r", MODE_ENV, env,
                        [m.value for m in CompileMode], setting)
    return CompileMode(setting)


def cache_dir() -> Path:
    """Where compiled objects live (see the module docstring)."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env).expanduser() / "mpc"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "formation-companion" / "mpc"


def compiler() -> str | None:
    """The C compiler's path, or None when there is none."""
    return shutil.which(os.environ.get("CC", "gcc"))


def structure_key(*serialised: str) -> str:
    """Hash of the problem's structure (serialised CasADi functions) with the build environment."""
    import casadi

    h = hashlib.sha256()
    for part in (casadi.__version__, platform.machine(), sys.platform, " ".join(FLAGS), *serialised):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:24]


def _generate(solver, c_path: Path) -> None:
    """Write the C source of ``solver``'s NLP functions to ``c_path``."""
    import casadi as ca

    gen = ca.CodeGenerator(c_path.name, {"with_header": False})
    gen.add(solver.oracle())
    for name in _FUNCTIONS:
        if solver.has_function(name):
            gen.add(solver.get_function(name))
    gen.generate(str(c_path.parent) + os.sep)


def _compile(c_path: Path, so_path: Path, cc: str) -> None:
    """``cc`` the source into ``so_path`` atomically (a temporary name, then a rename)."""
    tmp = so_path.with_name(f"{so_path.name}.{os.getpid()}.tmp")
    try:
        subprocess.run([cc, *FLAGS, str(c_path), "-o", str(tmp), "-lm"], check=True, capture_output=True)
        os.replace(tmp, so_path)
    finally:
        tmp.unlink(missing_ok=True)


def _take_lock(lock: Path) -> bool:
    """Create ``lock`` exclusively (a stale one is replaced); False when another process holds it."""
    try:
        if lock.exists() and time.time() - lock.stat().st_mtime > _LOCK_STALE_S:
            lock.unlink(missing_ok=True)
        os.close(os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        return True
    except FileExistsError:
        return False


def compiled_library(make_solver: Callable[[], object], name: str, key: str, mode: CompileMode) -> Path | None:
    """The shared object under ``key``, or None (run interpreted).

    ``make_solver()`` returns the interpreted ``nlpsol`` whose functions are compiled; it is called only
    when the source must be generated.

    See the module docstring for what each mode does. Never raises: any failure means interpreted.
    """
    if mode is CompileMode.OFF:
        return None
    d = cache_dir()
    so = d / f"{name}_{key}.so"
    if so.exists():
        return so
    if mode is CompileMode.CACHED:
        log.info("no compiled %s for this structure in %s: interpreted (mode cached)", name, d)
        return None
    cc = compiler()
    if cc is None:
        log.warning("no C compiler (%s) on the PATH: the %s NLP runs interpreted (about 1.7x slower)",
                    os.environ.get("CC", "gcc"), name)
        return None
    try:
        d.mkdir(parents=True, exist_ok=True)
        c_path = d / f"{name}_{key}.c"
        lock = d / f"{name}_{key}.lock"
        if not _take_lock(lock):
            if mode is CompileMode.WAIT:   # another process is compiling this structure: wait for it
                while lock.exists() and not so.exists():
                    time.sleep(1.0)
                return so if so.exists() else None
            log.info("compiled %s is being built by another process: interpreted for now", name)
            return None
        if mode is CompileMode.WAIT:
            t0 = time.perf_counter()
            try:
                _generate(make_solver(), c_path)
                _compile(c_path, so, cc)
            finally:
                c_path.unlink(missing_ok=True)
                lock.unlink(missing_ok=True)
            log.info("compiled %s (%s) in %.1f s", name, so, time.perf_counter() - t0)
            return so
        # AUTO: one background compile per key (the lock), this process stays interpreted
        try:
            _generate(make_solver(), c_path)
            with open(d / f"{name}_{key}.log", "wb") as err:
                subprocess.Popen([sys.executable, "-m", "companion.onboard.codecache", "--compile", str(c_path),
                                  str(so), str(lock), cc], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                 stderr=err, start_new_session=True,
                                 env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
        except BaseException:
            c_path.unlink(missing_ok=True)
            lock.unlink(missing_ok=True)
            raise
        log.warning("no compiled %s for this structure yet: compiling in the background (nice 19) into %s;"
                    " this process runs interpreted (build at install time: ./scripts/build-mpc)",
                    name, so)
    except Exception as exc:  # noqa: BLE001 - the planner must run whatever the file system does
        log.warning("compiled %s unavailable (%s): interpreted", name, exc)
    return None


def _background_main(c_path: str, so_path: str, lock: str, cc: str) -> int:
    try:
        os.nice(19)
        try:   # with autogroup scheduling, the new session's group must be lowered too
            Path("/proc/self/autogroup").write_text("19")
        except OSError:
            pass
        _compile(Path(c_path), Path(so_path), cc)
        return 0
    finally:
        Path(c_path).unlink(missing_ok=True)
        Path(lock).unlink(missing_ok=True)


@dataclass(frozen=True)
class Loader:
    """The ``CompiledFunctions`` loader of ``companion.core.follower`` for one ``CompileMode`` setting.

    Called with ``(name, structure, make_solver)``: the shared object for that structure (see the module
    docstring for what the mode in force does), or None. Never raises.
    """

    setting: str

    def __call__(self, name: str, structure: tuple, make_solver: Callable[[], object]) -> str | None:
        mode = effective_mode(self.setting)
        if mode is CompileMode.OFF:
            return None
        try:
            key = structure_key(*structure)
        except Exception as exc:  # noqa: BLE001
            log.warning("compiled %s unavailable (%s): interpreted", name, exc)
            return None
        so = compiled_library(make_solver, name, key, mode)
        return str(so) if so is not None else None


@functools.lru_cache(maxsize=None)
def loader(setting: str = CompileMode.AUTO.value) -> Loader:
    """The loader for a ``[mpc.follower] compiled`` setting (one object per setting, so that the core's
    per-process problem cache finds it again)."""
    return Loader(CompileMode(setting).value)


def build_for(settings: Sequence, names: Sequence[str]) -> list[tuple[str, bool, str | None]]:
    """Install step: compile (and wait for) the follower NLP of each ``FollowerSettings``."""
    import dataclasses

    from companion.core.follower import get_problem

    out = []
    for name, s in zip(names, settings):
        pr = get_problem(dataclasses.replace(s, compiled=CompileMode.WAIT.value), compiled=loader(CompileMode.WAIT.value))
        out.append((name, pr.compiled, pr.library))
        print(f"{name}: {'compiled' if pr.compiled else 'interpreted'} {pr.library or ''}", flush=True)
    return out


if __name__ == "__main__":
    # the background compile (``_start_background``) runs this module with --compile; the install step
    # is ``python -m companion.ground.build_mpc`` (``./scripts/build-mpc``)
    logging.basicConfig(level=logging.INFO)
    if len(sys.argv) >= 2 and sys.argv[1] == "--compile":
        sys.exit(_background_main(*sys.argv[2:6]))
    sys.exit("usage: python -m companion.ground.build_mpc [SCENARIO ...]")
