"""The ArduPilot adapter end to end on the simulator's ArduCopter personality (``python -m sim --autopilot
ardupilot``): GUIDED before arming, take-off above home, control from the first setpoint, GUID_OPTIONS
thrust, the GCS failsafe set by the SITL runner as an operator would. Skips (with the reason) when the
simulator has no ArduPilot personality."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from companion import scenario
from companion.ground import report, sitl
from tests.conftest import ROOT

DATA = Path(__file__).parent / "data"


def _sim_has_ardupilot() -> bool:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, "-m", "sim", "--help"], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=60)
    return "--autopilot" in res.stdout and "ardupilot" in res.stdout


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_a_leader_flies_on_the_arducopter_personality_and_lands(tmp_path):
    if not _sim_has_ardupilot():
        pytest.skip("the simulator has no ArduPilot personality (python -m sim --autopilot ardupilot)")
    sc = scenario.load(DATA / "sitl_solo.toml")
    # the personality's readiness (40 s, as ArduCopter SITL) shortened to 10 s: the companion still waits
    # for it (pre-arm and EKF_STATUS_REPORT), which tests/test_sim_ardupilot.py checks with short delays too
    run = sitl.run(sc, tmp_path, sitl.SitlSettings(autopilot="ardupilot", sim_args=("--ready-delay", "10")))
    m = sitl.sitl_metrics(run, report.compute_metrics(run.record))
    assert run.exit_codes == {"leader": 0}, run.exit_codes
    assert m["collisions"] == [] and m["all_reached_goal"], m["reached_goal"]
    ev = run.events["leader"]
    audit = next(e for e in ev if e["ev"] == "failsafe_audit")
    assert audit["action"] == "land" and "FS_GCS_ENABLE = 5" in audit["text"]
    assert next(e for e in ev if e["ev"] == "params")["GUID_OPTIONS"] == 8.0
    stream = next(e for e in ev if e["ev"] == "stream")
    assert stream["rate_min_1s_hz"] >= 50.0 and stream["track_err_rms_m"] < 0.3
    veh = run.truth["vehicles_detail"][0]
    assert not veh["armed"], veh
