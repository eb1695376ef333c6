"""The reliability tool: judging outcomes (pure), reading a run, and one fault flown in SITL (slow)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from companion.ground import reliability as R

ROOT = Path(__file__).resolve().parent.parent


def _ok(**kw) -> R.RunOutcome:
    base = dict(collisions=0, min_separation_m=0.8, min_obstacle_clearance_m=1.0,
                final_alt_m={"leader": 0.01, "f1": 0.0}, exit_codes={"leader": 0, "f1": 1}, detected_s=0.5,
                data_lost=0, injected=True)
    base.update(kw)
    return R.RunOutcome(**base)


EXP = R.Expectation("lands by failsafe", faulted_exit=(0, 1), others_exit=(0,), detect_within_s=2.0)


def test_a_clean_run_passes():
    assert R.judge([_ok()], EXP, "f1") == (True, "")


@pytest.mark.parametrize("change, words", [
    (dict(collisions=1), "contact"),
    (dict(final_alt_m={"leader": 0.0, "f1": 2.4}), "not every vehicle landed"),
    (dict(exit_codes={"leader": 1, "f1": 1}), "leader exited 1"),
    (dict(exit_codes={"leader": 0, "f1": 3}), "f1 exited 3"),
    (dict(detected_s=None), "detected after None"),
    (dict(detected_s=2.5), "detected after 2.5"),
    (dict(data_lost=2), "2 log record"),
    (dict(injected=False), "never injected"),
], ids=["collision", "still-flying", "other-exit", "faulted-exit", "undetected", "late", "lost-records",
        "not-injected"])
def test_each_broken_promise_fails_the_row(change, words):
    passed, why = R.judge([_ok(), _ok(**change)], EXP, "f1")
    assert not passed and words in why and why.startswith("run 2")


def test_summary_row_has_the_documented_keys_and_worst_values():
    f = R.Fault("x", "d", EXP, lambda s: R.Nothing(), "f1")
    row = R.summarise(f, [_ok(detected_s=0.4, min_separation_m=0.9), _ok(detected_s=1.1, min_separation_m=0.3)])
    for key in ("fault", "runs", "detected_s", "action", "collisions", "min_separation_m", "landed_safely",
                "data_lost", "passed"):
        assert key in row
    assert row["runs"] == 2 and row["detected_s"] == 1.1 and row["min_separation_m"] == 0.3 and row["passed"]


def test_outcome_reads_truth_and_logs(tmp_path):
    from companion.scenario import load

    sc = load(ROOT / "tests" / "data" / "sitl_trio.toml")
    truth = {"collisions": 0, "min_separation_m": 0.7, "min_obstacle_clearance_m": 1.2,
             "track_columns": ["t_s", "leader_n", "leader_e", "leader_d", "f1_n", "f1_e", "f1_d", "f2_n", "f2_e",
                               "f2_d"],
             "track": [[0, 0, 0, -2.5, 0, 0, -2.5, 0, 0, -2.5], [9, 1, 1, -0.02, 2, 2, 0.0, 3, 3, -1.5]]}
    for n, lines in {"leader": [{"ev": "start", "t_mono": 1.0}, {"ev": "decision", "t_mono": 10.4},
                                {"ev": "end", "t_mono": 20.0}],
                     "f1": [{"ev": "start", "t_mono": 1.0}],                      # killed: no end record
                     "f2": [{"ev": "start", "t_mono": 1.0}, {"ev": "end", "t_mono": 20.0}]}.items():
        d = tmp_path / "logs" / n
        d.mkdir(parents=True)
        (d / f"{n}.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + ("\n{broken" if n == "f2" else "\n"))
    o = R.outcome_from_run(sc, tmp_path, truth, {"leader": 0, "f1": -9, "f2": 0}, 10.0, killed={"f1"})
    assert o.final_alt_m == {"leader": pytest.approx(0.02), "f1": 0.0, "f2": pytest.approx(1.5)}
    assert o.detected_s == pytest.approx(0.4)
    assert o.data_lost == 1                      # f2's broken line; f1 was killed, so no end record is fine
    assert not R.landed(o, 0.15)


def test_every_fault_the_issue_names_is_there():
    from companion.scenario import load

    names = {f.name for f in R.faults_for(load(ROOT / "config" / "scenarios" / "leader_avoidance.toml"))}
    assert {"follower_frozen", "follower_killed", "leader_killed", "follower_restarted", "mavlink_lossy",
            "mavlink_delayed", "mavlink_duplicated", "mavlink_blackout_2s", "mavlink_blackout_5s", "wind_gusts",
            "cpu_hogs", "rogue_zenoh_peer", "mavlink_spoofer"} <= names


def test_cli_refuses_unknown_faults(capsys):
    assert R.main(["--only", "meteor", "--scenario", str(ROOT / "tests" / "data" / "sitl_trio.toml")]) == 2
    assert "unknown fault" in capsys.readouterr().err
