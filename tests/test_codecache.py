"""Compiled follower NLP functions cached on disk: built once per structure, reused by later processes,
identical plans to the interpreted functions, a logged fallback without a C compiler."""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from companion.core import follower
from companion.core.elements import Element, Trajectory, TrajState
from companion.core.follower import FollowerMPC, FollowerSettings, Slot
from companion.core.obstacles import Box
from companion.onboard import codecache

ROOT = Path(__file__).resolve().parent.parent
TINY = dict(n_elements=2, samples_per_element=1, n_object_slots=1)   # compiles in seconds


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(codecache.CACHE_ENV, str(tmp_path))
    monkeypatch.delenv(codecache.MODE_ENV, raising=False)
    saved = dict(follower._CACHE)
    follower._CACHE.clear()   # build again in this test (the per-process cache would hide the disk)
    yield tmp_path / "mpc"
    follower._CACHE.clear()
    follower._CACHE.update(saved)


def _solve(settings: FollowerSettings):
    leader = Trajectory(0.0, (0.0, 0.0, -2.0), 0.0, [Element(1.0, 0.0, 0.0, 60.0)])
    box = Box((4.0, 0.6, -3.0), (4.6, 1.4, -1.0), "b")
    mpc = FollowerMPC(settings, Slot(1.5, 1.0, 0.0), [box], compiled=codecache.loader(settings.compiled))
    st = TrajState(2.0, np.array([0.3, 0.9, -2.1]), np.array([1.0, 0.0, 0.0]), np.zeros(3), 0.0, 0.0)
    return mpc, mpc.solve(2.0, st, leader)


def _load_in_new_process(cache_root: Path) -> dict:
    code = ("import json, logging; logging.basicConfig(level=logging.INFO)\n"
            "from companion.core import follower as F\n"
            "from companion.onboard import codecache\n"
            "pr = F.get_problem(F.FollowerSettings(n_elements=2, samples_per_element=1, n_object_slots=1, "
            "compiled='cached'), compiled=codecache.loader('cached'))\n"
            "print(json.dumps({'compiled': pr.compiled, 'library': pr.library}))\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT), **{codecache.CACHE_ENV: str(cache_root)})
    env.pop(codecache.MODE_ENV, None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(codecache.compiler() is None, reason="no C compiler on this machine")
def test_compiled_once_then_loaded_by_another_process_with_identical_plans(cache):
    mpc_c, res_c = _solve(FollowerSettings(**TINY, compiled="wait"))
    assert mpc_c.problem.compiled
    lib = Path(mpc_c.problem.library)
    assert lib.parent == cache and lib.exists()
    assert not list(cache.glob("*.c")) and not list(cache.glob("*.lock"))   # only the object stays
    # the warm start's constraint evaluations use the object's compiled nlp_g: the same values
    pr = mpc_c.problem
    assert pr.g_eval is not pr.nlp_g
    rng = np.random.default_rng(5)
    w, p = rng.normal(size=pr.n_x), rng.normal(size=pr.n_p)
    np.testing.assert_allclose(pr.g_eval(w, p).full(), pr.nlp_g(w, p).full(), rtol=1e-12, atol=1e-12)
    mtime = lib.stat().st_mtime_ns
    # another process with the same structure loads it and compiles nothing
    other = _load_in_new_process(cache.parent)
    assert other == {"compiled": True, "library": str(lib)}
    assert lib.stat().st_mtime_ns == mtime and len(list(cache.glob("*.so"))) == 1
    # the compiled functions give the interpreted functions' plan
    mpc_i, res_i = _solve(FollowerSettings(**TINY, compiled="off"))
    assert not mpc_i.problem.compiled
    assert res_c.status == res_i.status and res_c.status.usable
    assert res_c.iterations == res_i.iterations
    np.testing.assert_allclose([[e.v_tau_mps, e.v_nu_mps, e.omega_radps] for e in res_c.elements],
                               [[e.v_tau_mps, e.v_nu_mps, e.omega_radps] for e in res_i.elements], atol=1e-6)


def test_another_structure_has_another_key(cache):
    a = follower._build(FollowerSettings(**TINY, compiled="off"))
    b = follower._build(FollowerSettings(**{**TINY, "n_object_slots": 2}, compiled="off"))
    ka = codecache.structure_key(a.nlp_f.serialize(), a.nlp_g.serialize())
    kb = codecache.structure_key(b.nlp_f.serialize(), b.nlp_g.serialize())
    assert ka != kb
    assert ka == codecache.structure_key(a.nlp_f.serialize(), a.nlp_g.serialize())


def test_without_a_compiler_it_runs_interpreted_and_says_so(cache, monkeypatch, caplog):
    monkeypatch.setenv("CC", "no-such-compiler-xyz")
    with caplog.at_level(logging.WARNING, logger="companion.onboard.codecache"):
        mpc, res = _solve(FollowerSettings(**TINY, compiled="wait"))
    assert not mpc.problem.compiled and res.status.usable
    assert any("no C compiler" in r.getMessage() for r in caplog.records)
    assert not cache.exists() or not list(cache.glob("*.so"))


def test_cached_mode_never_compiles_and_env_overrides_the_setting(cache, monkeypatch):
    mpc, res = _solve(FollowerSettings(**TINY, compiled="cached"))
    assert not mpc.problem.compiled and res.status.usable
    assert not cache.exists() or not list(cache.iterdir())
    monkeypatch.setenv(codecache.MODE_ENV, "off")
    assert codecache.effective_mode("wait") is codecache.CompileMode.OFF


def test_a_damaged_cache_file_falls_back_to_interpreted(cache, monkeypatch):
    cache.mkdir(parents=True)
    bad = cache / "follower_damaged.so"
    bad.write_bytes(b"not a shared object")
    monkeypatch.setattr(codecache, "compiled_library", lambda make, name, key, mode: bad)
    mpc, res = _solve(FollowerSettings(**TINY, compiled="cached"))
    assert not mpc.problem.compiled and res.status.usable


def test_bad_mode_is_rejected():
    with pytest.raises(ValueError, match="compiled must be one of"):
        FollowerSettings(compiled="sometimes")


@pytest.mark.slow
@pytest.mark.skipif(codecache.compiler() is None, reason="no C compiler on this machine")
def test_auto_mode_compiles_in_the_background_for_the_next_process(cache):
    mpc, res = _solve(FollowerSettings(**TINY, compiled="auto"))
    assert not mpc.problem.compiled and res.status.usable   # this process does not wait for the compile
    deadline = time.monotonic() + 300.0
    while time.monotonic() < deadline and not list(cache.glob("*.so")):
        time.sleep(1.0)
    while time.monotonic() < deadline and list(cache.glob("*.lock")):
        time.sleep(0.5)
    assert len(list(cache.glob("*.so"))) == 1 and not list(cache.glob("*.c"))
    assert _load_in_new_process(cache.parent)["compiled"]


def test_the_core_compiles_nothing_without_a_loader(cache, monkeypatch):
    """The planning core never compiles or reads the environment: without a loader it is interpreted,
    whatever the setting and FORMATION_MPC_COMPILE say."""
    monkeypatch.setenv(codecache.MODE_ENV, "wait")
    pr = follower.get_problem(FollowerSettings(**TINY, compiled="wait"))
    assert not pr.compiled and not cache.exists()
