"""The clearance-under-load tool's judgement (``companion/ground/clearance.py``; its flights are SITL runs,
flown by ``./scripts/clearance_runs``) and its refusal of bad arguments before any process starts."""
from __future__ import annotations

import pytest

from companion.ground import clearance


def _row(margin, downwash=0.0, contacts=0, outcome="reached", codes=None):
    return {"margin_m": margin, "downwash_s": downwash, "contacts": contacts, "outcome": outcome,
            "exit_codes": {"leader": 0, "f1": 0} if codes is None else codes}


def test_every_run_must_keep_r_a_stay_out_of_downwash_and_touch_nobody():
    ok = clearance.summary([_row(0.12), _row(0.02), _row(0.30)])
    assert ok["passed"] and ok["margin_worst_m"] == 0.02 and ok["margin_median_m"] == 0.12
    assert not clearance.summary([_row(0.12), _row(-0.01)])["passed"]          # one run below r_a
    assert not clearance.summary([_row(0.12), _row(0.2, downwash=0.3)])["passed"]   # in a downwash column
    assert not clearance.summary([_row(0.12), _row(0.2, contacts=1)])["passed"]
    assert not clearance.summary([_row(0.12), {"margin_m": None, "downwash_s": None, "contacts": 0}])["passed"]
    assert not clearance.summary([])["passed"]
    # a run that did not fly (the companions lost their autopilots before take-off) measures nothing
    assert not clearance.summary([_row(1.05, outcome="time_limit", codes={"leader": 1, "f1": 1})])["passed"]
    assert not clearance.summary([_row(0.5, codes={"leader": 0, "f1": 1})])["passed"]


@pytest.mark.parametrize("args", [["--runs", "0"], ["--hogs", "-1"], ["--scenario", "no_such_scenario"]])
def test_bad_arguments_exit_2(args, capsys):
    assert clearance.main(args) == 2
    assert "clearance_runs:" in capsys.readouterr().err
