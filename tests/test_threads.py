"""The companion's entry point runs its numerics single-threaded (companion/threads.py) unless told otherwise."""
from __future__ import annotations

import os
import subprocess
import sys

from companion.threads import THREAD_VARIABLES, single_threaded_numerics


def test_unset_thread_counts_become_one_and_set_ones_are_kept():
    env = {"OMP_NUM_THREADS": "4"}
    got = single_threaded_numerics(env)
    assert got == {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "4", "MKL_NUM_THREADS": "1"}
    assert env["OPENBLAS_NUM_THREADS"] == "1" and env["OMP_NUM_THREADS"] == "4"


def _companion_env(extra: dict) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES}
    env.update(extra)
    return env


def test_the_companion_process_sets_one_blas_thread_before_numpy_loads():
    code = "import os, companion.__main__; print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['OMP_NUM_THREADS'])"
    out = subprocess.run([sys.executable, "-c", code], env=_companion_env({}), capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.split() == ["1", "1"]
    # an operator's explicit setting wins
    out = subprocess.run([sys.executable, "-c", code], env=_companion_env({"OPENBLAS_NUM_THREADS": "2"}),
                         capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.split() == ["2", "1"]
    # and numpy is not loaded by the time the variables are set (they would have no effect then)
    out = subprocess.run([sys.executable, "-X", "importtime", "-c", "import companion.__main__"],
                         env=_companion_env({}), capture_output=True, text=True, check=True, timeout=60)
    lines = [ln.rsplit("|", 1)[-1].strip() for ln in out.stderr.splitlines() if "|" in ln]
    assert "companion.threads" in lines
    assert "numpy" not in lines[:lines.index("companion.threads")]
