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


def _tlog(n: int, t0_us: int = 1_797_000_000_000_000) -> list[bytes]:
    """``n`` tlog records as the companion writes them (stamp + a signed-size MAVLink 2 HEARTBEAT)."""
    from pymavlink.dialects.v20 import common as mav

    m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for k in range(n):
        frame = m.heartbeat_encode(2, 12, 0, 0, 4).pack(m)
        out.append((t0_us + 20_000 * k).to_bytes(8, "big") + frame)
    return out


def test_tlog_records_torn_or_unreadable_count_as_lost_and_a_kill_may_tear_one():
    recs = _tlog(50)
    clean = b"".join(recs)
    assert R.tlog_lost(clean) == 0
    torn_tail = clean + recs[0][:11]                       # the last record half written
    assert R.tlog_lost(torn_tail) == 1 and R.tlog_lost(torn_tail, torn_allowed=1) == 0
    # killed mid-record, then restarted: the new process appends after the torn record
    restarted = b"".join(recs[:20]) + recs[20][:13] + b"".join(recs[21:])
    assert R.tlog_lost(restarted) == 1 and R.tlog_lost(restarted, torn_allowed=1) == 0
    garbage = b"".join(recs[:10]) + b"\x00garbage\xff" * 5 + b"".join(recs[10:30]) + b"\x01" * 40 + b"".join(recs[30:])
    assert R.tlog_lost(garbage) == 2 and R.tlog_lost(garbage, torn_allowed=1) == 1


def test_outcome_counts_a_missing_or_torn_tlog(tmp_path):
    from companion.scenario import load

    sc = load(ROOT / "tests" / "data" / "sitl_trio.toml")
    truth = {"collisions": 0, "track": []}
    for n in ("leader", "f1", "f2"):
        d = tmp_path / "logs" / n
        d.mkdir(parents=True)
        (d / f"{n}.jsonl").write_text("\n".join(json.dumps(x) for x in (
            {"ev": "start", "t_mono": 1.0}, {"ev": "clock", "t_mono": 2.0}, {"ev": "end", "t_mono": 20.0})) + "\n")
    recs = _tlog(10)
    (tmp_path / "logs" / "leader" / "leader.tlog").write_bytes(b"".join(recs))
    (tmp_path / "logs" / "f1" / "f1.tlog").write_bytes(b"".join(recs) + recs[0][:9])   # torn, not killed
    o = R.outcome_from_run(sc, tmp_path, truth, {"leader": 0, "f1": 0, "f2": 0}, None, killed=set())
    assert o.data_lost == 2                        # f1's torn record, f2's tlog missing
    o = R.outcome_from_run(sc, tmp_path, truth, {"leader": 0, "f1": 0, "f2": 0}, None, killed={"f1"})
    assert o.data_lost == 1                        # a killed f1 may tear its last record


def test_the_simulators_speed_is_read_from_its_log(tmp_path):
    log = tmp_path / "sim.log"
    log.write_text("x INFO running 4 px4 vehicle(s) at 1x real time\n"
                   "x INFO stopped after 43.5 s sim (0.73x real time, 20.9 % CPU, 7516 overruns); contacts: 0\n")
    assert R.sim_realtime(log) == 0.73
    assert R.sim_realtime(tmp_path / "absent.log") is None
    f = R.Fault("x", "d", EXP, lambda s: R.Nothing(), "f1")
    row = R.summarise(f, [_ok(sim_realtime=0.9), _ok(sim_realtime=0.52), _ok()])
    assert row["sim_realtime_min"] == 0.52
